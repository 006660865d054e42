"""The console in a real browser (Debian's chromium through Playwright): add a patient, design a
protocol with its preview, plan it, run it on the twin with the live view updating, stop it from
the page, the dead-man stop when the controlling tab closes, a second tab refused control.
Screenshots of each page go to build/console-screenshots/."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

from ankle_ocp.formats.runlog import read_run_log
from tests.app.console.conftest import shot, write_visit_model

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _motion(page) -> dict:
    return page.evaluate("fetch('/api/state').then(r => r.json())")["motion"] or {}


def _wait(page, predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = predicate()
        if v:
            return v
        page.wait_for_timeout(50)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def _confirm_neutral(page) -> None:
    page.wait_for_selector("#prompt:not([hidden])", timeout=30000)
    assert page.is_disabled("#confirm-neutral")              # not before the three checks
    for box in page.query_selector_all(".neutral-check"):
        box.check()
    page.click("#confirm-neutral")


def _start_run(page) -> None:
    page.click("#run")
    _confirm_neutral(page)                                   # a simulated board is new at each connection
    _wait(page, lambda: page.evaluate("window.__ticksSeen || 0") > 150, 60, "the live view to update")


def test_console_in_the_browser_on_the_twin(server, chromium):
    t_all = time.monotonic()
    ctx = chromium.new_context(viewport={"width": 1280, "height": 900})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server.url + "patients")
    # add a patient: a name is refused, a code is taken
    page.fill("input[name=pid]", "Jane")
    page.fill("input[name=df]", "20"), page.fill("input[name=pf]", "40")
    page.fill("input[name=inv]", "30"), page.fill("input[name=ev]", "15")
    page.click("#add-patient button[type=submit]")
    assert "never a name" in page.inner_text("#add-error")
    page.fill("input[name=pid]", "P0042")
    page.click("#add-patient button[type=submit]")
    page.wait_for_url("**/patients/P0042")
    page.goto(server.url + "patients")
    shot(page, "patients")
    page.click("text=P0042")
    page.click("#new-visit")
    page.wait_for_url("**/patients/P0042/visits/1")
    write_visit_model(server.store, "P0042", 1)
    page.reload()
    page.wait_for_function("window.__visitReady === true")
    page.click("#take")
    page.wait_for_function("document.getElementById('lease').textContent === 'you control the rig'")

    # protocol design: a target beyond the recorded ROM is named and cannot be saved
    row = "#exercises tbody tr:nth-child(1)"
    page.fill(f"{row} [data-k=df_deg]", "25")
    page.wait_for_function("document.getElementById('design-error').textContent.includes('exceeds rom_deg.df')")
    assert page.is_disabled("#save-protocol")
    assert "bad" in page.get_attribute(f"{row} [data-k=df_deg]", "class")
    page.fill(f"{row} [data-k=df_deg]", "abc")
    page.wait_for_function("document.getElementById('design-error').textContent.includes(\"expected a number, got 'abc'\")")
    page.fill(f"{row} [data-k=df_deg]", "12")
    page.fill(f"{row} [data-k=pf_deg]", "20")
    page.fill(f"{row} [data-k=reps]", "4")
    page.click("#add-exercise")
    t_edit = time.monotonic()
    page.wait_for_function("document.getElementById('preview-line').textContent.startsWith('Duration')")
    preview_s = time.monotonic() - t_edit
    assert not page.is_disabled("#save-protocol")
    shot(page, "protocol-preview")
    page.fill("#protocol-name", "pumps")
    page.click("#save-protocol")
    page.wait_for_function("document.getElementById('save-line').textContent === 'saved as pumps'")
    assert (server.store / "P0042" / "protocols" / "pumps.toml").is_file()
    page.click("#plan")
    page.wait_for_function("document.getElementById('plan-line').textContent.startsWith('Planned pumps')")

    # run on the twin, the live view updating, then the stop button mid-run
    _start_run(page)
    row_now = page.evaluate("window.__lastRow")
    assert row_now["phase"] in ("approach", "plan") and row_now["df_deg"] is not None
    page.wait_for_timeout(1000)
    page.click("#stop")
    m = _wait(page, lambda: (lambda m: m if m.get("state") == "stopped" else None)(_motion(page)), 30, "the stop")
    latency_ms = (m["soft_stop_began_at"] - page.evaluate("window.__stopClickedAt")) * 1000
    page.wait_for_function("document.getElementById('motion-line').textContent.includes('stopped by operator')")
    shot(page, "visit-stopped")
    assert 0 < latency_ms < 100, f"stop acted on {latency_ms:.0f} ms after the click"
    runs = json.loads((server.store / "P0042" / "visit-1" / "runs.json").read_text())
    assert runs[-1]["outcome"] == "stopped" and runs[-1]["stop_reason"] == "stopped by operator"
    lg = read_run_log(server.store / "P0042" / "visit-1" / runs[-1]["log"])
    phase = np.array(lg["phase"])
    assert phase[-1] == "park" and (phase == "stop").sum() > 3 and (phase == "park").sum() > 10
    assert any("stopped: stopped by operator" in c for c in lg.comments)

    # a second tab watches: its take-control is refused and it is told who holds the rig
    other = ctx.new_page()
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
    shot(page, "visit-live")                   # (a full-page screenshot takes seconds: not before the stop)
    t_close = time.time()
    page.close()
    m = _wait(other, lambda: (lambda m: m if m.get("state") == "stopped" else None)(_motion(other)), 30, "the dead-man")
    deadman_ms = (m["soft_stop_began_at"] - t_close) * 1000
    assert m["stop_source"] == "dead-man" and m["stop_reason"].startswith("dead-man")
    silence_ms = m["deadman_silence_s"] * 1000
    assert 500 < silence_ms < 600, f"the dead-man tripped after {silence_ms:.0f} ms without a heartbeat"
    assert 0 < m["soft_stop_began_at"] - m["stop_requested_at"] < 0.1
    assert deadman_ms < 2000, f"dead-man stop began {deadman_ms:.0f} ms after the tab was asked to close"
    runs = json.loads((server.store / "P0042" / "visit-1" / "runs.json").read_text())
    assert runs[-1]["stop_reason"] == "dead-man"
    assert read_run_log(server.store / "P0042" / "visit-1" / runs[-1]["log"])["phase"][-1] == "park"
    other.reload()
    other.wait_for_function("window.__visitReady === true")
    shot(other, "visit-after-deadman")
    assert not errors, errors
    print(f"\nconsole browser test (twin): stop latency {latency_ms:.0f} ms, dead-man tripped after {silence_ms:.0f} ms "
          f"without a heartbeat, soft stop {deadman_ms:.0f} ms after page.close(), preview {preview_s:.2f} s, whole test {time.monotonic() - t_all:.1f} s")
    ctx.close()
