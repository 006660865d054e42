"""The console in a real browser (Debian's chromium through Playwright) on the twin: add a patient,
home, the designed session with the live view updating, a protocol designed with its preview,
planned and run, the stop pressed mid-run (the log ends with park rows, the record holds the run
with its stop reason), a second tab refused control, the dead-man stop when the controlling tab
closes. Screenshots of each page go to build/console-screenshots/."""
from __future__ import annotations

import time

import numpy as np
import pytest

from ankle_ocp.formats.runlog import read_run_log
from hil.stream import OPERATOR_STOP
from tests.app.console.conftest import shot

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _motion(page) -> dict:
    """The console's current motion, asked with the page's cookies (not in the page: it may be reloading)."""
    return page.request.get(page.url.split("/patients")[0] + "/api/state").json()["motion"] or {}


def _wait(page, predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = predicate()
        if v:
            return v
        page.wait_for_timeout(50)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def _ended(page, timeout_s: float, what: str) -> dict:
    return _wait(page, lambda: (lambda m: m if m.get("id") and not m.get("active") else None)(_motion(page)),
                 timeout_s, what)


def _confirm_neutral(page, timeout_s: float = 60) -> None:
    page.wait_for_selector("#prompt:not([hidden])", timeout=timeout_s * 1000)
    assert page.is_disabled("#confirm-neutral")              # not before the three checks
    for box in page.query_selector_all(".neutral-check"):
        box.check()
    page.click("#confirm-neutral")
    page.wait_for_selector("#prompt", state="hidden", timeout=30000)


def _start_run(page, ticks: int = 150) -> None:
    seen = page.evaluate("window.__ticksSeen || 0")
    page.click("#run")
    _confirm_neutral(page)                                   # a simulated board is new at each connection
    _wait(page, lambda: page.evaluate("window.__ticksSeen || 0") > seen + ticks, 60, "the live view to update")


def _press_stop(page) -> float:
    """A mouse click on the stop bar's button, as a hand makes it (no waiting for the page to be
    idle: a busy page must still be stoppable); the time of the click."""
    box = page.locator("#stop").bounding_box()
    t = time.time()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    return t


def _stop_latency(page, t_click: float, m: dict) -> tuple[float, str]:
    """The stop's latency from the click in its parts. Asserted: the page's handler to the first
    soft-stop tick (the console's sending, the server and the host's loop) under 100 ms, the live
    view cheap enough (20 ms a frame on average) not to hold a press, the whole under 400 ms. The
    browser's own wait before the page sees the press (a starved machine, H42) is said, not asserted."""
    pressed, handler, d = page.evaluate("[window.__stopPressedAt, window.__stopClickedAt, window.__drawn]")
    ms = lambda a, b: 1000 * (b - a)                                   # noqa: E731
    total = ms(t_click, m["soft_stop_began_at"])
    frame = d["ms"] / max(d["n"], 1)
    text = (f"{total:.0f} ms from the click: to the browser {ms(t_click, pressed):.0f}, the browser to the page's handler "
            f"{ms(pressed, handler):.0f}, to the server {ms(handler, m['stop_requested_at']):.0f}, to the soft stop "
            f"{ms(m['stop_requested_at'], m['soft_stop_began_at']):.0f} ms; the live view {frame:.1f} ms a frame "
            f"(longest {d['max']:.0f} ms, {d['n']} frames)")
    assert 0 < ms(handler, m["soft_stop_began_at"]) < 100, text
    assert frame < 20, text
    assert 0 < total < 400, text
    return total, text


def _view_turns_with_the_mouse(page) -> None:
    """The 3-D view (drawn in its worker) drew the motion and turns when the mouse drags it."""
    v = page.evaluate("window.__view3d")
    assert v["worker"] and v["error"] is None and v["frames"] > 20, v
    canvas = page.locator("#foot3d")
    before = canvas.screenshot()
    box = canvas.bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    frames = page.evaluate("window.__view3d.frames")
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 120, y + 30, steps=8)
    page.mouse.up()
    page.wait_for_function(f"window.__view3d.frames > {frames}")
    page.wait_for_timeout(200)
    assert canvas.screenshot() != before


def _take_control(page) -> None:
    page.click("#take")
    page.wait_for_function("document.getElementById('lease').textContent === 'you control the rig'")


def test_console_in_the_browser_on_the_twin(server, chromium):
    t_all = time.monotonic()
    ctx = chromium.new_context(viewport={"width": 1280, "height": 1100})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server.url + "patients")
    # add a patient: a name is refused, a code is taken (with the ROM measured today)
    page.fill("input[name=pid]", "JaneDoe")
    page.fill("input[name=df]", "20"), page.fill("input[name=pf]", "40")
    page.fill("input[name=inv]", "30"), page.fill("input[name=ev]", "15")
    page.click("#add-patient button[type=submit]")
    assert "looks like a name" in page.inner_text("#add-error")
    page.fill("input[name=pid]", "P0042")
    page.click("#add-patient button[type=submit]")
    page.wait_for_url("**/patients/P0042")
    page.click("#new-visit")
    page.wait_for_url("**/patients/P0042/visits/1")
    page.wait_for_function("window.__visitReady === true")
    _take_control(page)

    # home: the neutral confirmation as guided steps
    page.click("#home")
    _confirm_neutral(page)
    m = _ended(page, 60, "the homing")
    assert m["kind"] == "home" and m["state"] == "done", m

    # the designed session on the twin, the live view updating during the acquisitions
    page.fill("#session-s", "30")
    page.fill("#first-s", "15")
    t_session = time.monotonic()
    page.click("#session")
    _confirm_neutral(page, 180)                               # the first acquisition's board
    _wait(page, lambda: page.evaluate("window.__ticksSeen || 0") > 300, 120, "the live view during the acquisition")
    shot(page, "visit-session", full_page=False)
    _confirm_neutral(page, 180)                               # the second acquisition's board
    m = _ended(page, 300, "the designed session")
    session_s = time.monotonic() - t_session
    assert m["kind"] == "session" and m["state"] == "done" and "new visit 1: registered" in m["message"], \
        (m["state"], m.get("message"), m.get("lines"))
    page.wait_for_selector("#design", timeout=30000)          # the page reloaded: the model, the designer
    page.wait_for_function("window.__visitReady === true")
    with server.record() as rec:
        row = rec.visits("P0042")[0]
        sessions = [f for f in rec.visit_files("P0042", 1) if f.startswith("session_")]
        assert row.acquisitions == len(sessions) >= 2 and row.model is not None
    assert "TTJ (DF/PF)" in page.inner_text("#model-card")

    # protocol design: a target beyond the recorded ROM is named and cannot be saved
    row = "#exercises tbody tr:nth-child(1)"
    page.fill(f"{row} [data-k=df_deg]", "25")
    page.wait_for_function("document.getElementById('design-error').textContent.includes('exceeds rom_deg.df')")
    assert page.is_disabled("#save-protocol")
    assert "bad" in page.get_attribute(f"{row} [data-k=df_deg]", "class")
    page.fill(f"{row} [data-k=df_deg]", "abc")
    page.wait_for_function("document.getElementById('design-error').textContent.includes(\"expected a number, found 'abc'\")")
    page.fill(f"{row} [data-k=df_deg]", "12")
    page.fill(f"{row} [data-k=pf_deg]", "20")
    page.fill(f"{row} [data-k=reps]", "4")
    page.click("#add-exercise")
    t_edit = time.monotonic()
    page.wait_for_function("window.__previewSettled()", timeout=60000)
    line = page.inner_text("#preview-line")
    assert line.startswith("Duration"), (line, page.inner_text("#design-error"))
    preview_s = time.monotonic() - t_edit
    assert not page.is_disabled("#save-protocol")
    page.locator("#design").scroll_into_view_if_needed()
    shot(page, "protocol-preview")
    page.fill("#protocol-name", "pumps")
    page.click("#save-protocol")
    page.wait_for_function("document.getElementById('save-line').textContent === 'saved as pumps'")
    with server.record() as rec:
        assert [p.name for p in rec.protocols("P0042")] == ["pumps"]
    page.click("#plan")
    _wait(page, lambda: page.inner_text("#plan-line").startswith(("Planned pumps", "the ", "this ", "no ", "expected")),
          120, "the plan")
    assert page.inner_text("#plan-line").startswith("Planned pumps"), page.inner_text("#plan-line")

    # run, the live view updating, then the stop button mid-run
    _start_run(page)
    row_now = page.evaluate("window.__lastRow")
    assert row_now["phase"] in ("approach", "plan") and row_now["df_deg"] is not None
    page.wait_for_timeout(1000)
    assert _motion(page)["state"] == "moving", _motion(page)
    t_click = _press_stop(page)
    m = _ended(page, 30, "the stop")
    assert m["state"] == "stopped" and m["stop_source"] == "button"
    _, latency = _stop_latency(page, t_click, m)
    page.wait_for_function("document.getElementById('motion-line').textContent.includes('stopped by operator')")
    page.wait_for_function("window.__filesRefreshed >= 1")
    assert "stopped by operator" in page.inner_text("#runs")
    shot(page, "visit-stopped")
    with server.record() as rec:
        runs = rec.visit_runs("P0042", 1)
    assert [(r.log_name, r.outcome, r.stop_reason) for r in runs] == [("run_log.csv", "stopped", OPERATOR_STOP)]
    lg = read_run_log(server.work / "P0042" / "visit-1" / "run_log.csv")
    phase = np.array(lg["phase"])
    assert phase[-1] == "park" and (phase == "stop").sum() > 3 and (phase == "park").sum() > 10
    assert any("stopped: stopped by operator" in c for c in lg.comments)

    # a second tab watches: its take-control is refused and it is told who holds the rig
    other = ctx.new_page()
    other.on("pageerror", lambda e: errors.append(str(e)))
    other.goto(page.url)
    other.wait_for_function("window.__visitReady === true")
    other.wait_for_function("document.getElementById('lease-line').textContent.startsWith('Watching')")
    assert other.is_disabled("#take") and other.is_disabled("#run")
    r = other.evaluate("""fetch('/api/lease', {method: 'POST', headers: {'Content-Type': 'application/json',
        'X-CSRF-Token': document.querySelector('meta[name=csrf]').content},
        body: JSON.stringify({tab: document.querySelector('meta[name=tab]').content})}).then(r => r.status)""")
    assert r == 409
    shot(other, "second-tab-watching")

    # the dead-man: the controlling tab closes mid-run
    _start_run(page)
    page.wait_for_timeout(1500)
    shot(page, "visit-live", full_page=False)
    t_close = time.time()
    page.close()
    m = _ended(other, 30, "the dead-man")
    deadman_ms = (m["soft_stop_began_at"] - t_close) * 1000
    assert m["stop_source"] == "dead-man" and m["stop_reason"].startswith("dead-man"), m
    silence_ms = m["deadman_silence_s"] * 1000
    assert 500 < silence_ms < 600, f"the dead-man tripped after {silence_ms:.0f} ms without a heartbeat"
    assert 0 < m["soft_stop_began_at"] - m["stop_requested_at"] < 0.1
    assert deadman_ms < 2000, f"dead-man stop began {deadman_ms:.0f} ms after the tab was asked to close"
    assert m["result"]["log"] == "run_log-2.csv"
    assert read_run_log(server.work / "P0042" / "visit-1" / "run_log-2.csv")["phase"][-1] == "park"
    other.reload()
    other.wait_for_function("window.__visitReady === true")
    shot(other, "visit-after-deadman")
    other.goto(server.url + "patients/P0042")
    other.wait_for_selector("#progress img")
    shot(other, "patient")
    other.goto(server.url + "patients")
    shot(other, "patients")
    assert not errors, errors
    print(f"\nconsole browser test (twin): stop {latency}; dead-man tripped after {silence_ms:.0f} ms "
          f"without a heartbeat, soft stop {deadman_ms:.0f} ms after page.close(), preview {preview_s:.2f} s, "
          f"designed session {session_s:.1f} s, whole test {time.monotonic() - t_all:.1f} s")
    ctx.close()
