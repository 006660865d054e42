"""The console's stop button and dead-man on the real firmware (the emulator), in the browser."""
from __future__ import annotations

import time

import pytest

from ankle_ocp.formats.runlog import read_run_log
from hil.stream import OPERATOR_STOP
from tests.app.console.conftest import prepare_visit, shot, start_server
from tests.app.console.test_browser import (_ended, _motion, _press_stop, _start_run, _stop_latency, _take_control,
                                            _view_turns_with_the_mouse)

pytestmark = [pytest.mark.browser, pytest.mark.slow]

PROTOCOL = {"rest_s": 1.0, "rom_deg": {"df": 20, "pf": 40, "inv": 30, "ev": 15},
            "exercise": [{"kind": "dfpf", "df_deg": 12, "pf_deg": 20, "reps": 4, "max_speed_dps": 20}]}


def test_stop_and_dead_man_on_the_emulator(tmp_path, chromium, emulator_built):
    db, folder = prepare_visit(tmp_path, PROTOCOL)
    server = start_server(tmp_path, rig="emulator", db=db)
    ctx = chromium.new_context(viewport={"width": 1280, "height": 1100})
    try:
        page = ctx.new_page()
        page.goto(server.url + "patients/P0007/visits/1")
        page.wait_for_function("window.__visitReady === true")
        _take_control(page)
        _start_run(page)
        page.wait_for_timeout(1000)
        assert _motion(page)["state"] == "moving", _motion(page)
        t_click = _press_stop(page)
        m = _ended(page, 60, "the stop")
        assert m["state"] == "stopped" and m["stop_source"] == "button", m
        _, latency = _stop_latency(page, t_click, m)
        lg = read_run_log(folder / "run_log.csv")
        assert lg["phase"][-1] == "park" and "emulator" in lg.comments[0]
        with server.record() as rec:
            runs = rec.visit_runs("P0007", 1)
        assert [(r.outcome, r.stop_reason) for r in runs] == [("stopped", OPERATOR_STOP)]
        page.wait_for_function("window.__filesRefreshed >= 1")
        shot(page, "emulator-stopped")
        _view_turns_with_the_mouse(page)
        # the dead-man: a second page watches while the controlling one closes mid-run
        other = ctx.new_page()
        other.goto(server.url + "patients/P0007/visits/1")
        other.wait_for_function("window.__visitReady === true")
        _start_run(page)
        page.wait_for_timeout(500)
        t_close = time.time()
        page.close()
        m = _ended(other, 60, "the dead-man")
        deadman_ms = (m["soft_stop_began_at"] - t_close) * 1000
        silence_ms = m["deadman_silence_s"] * 1000
        assert m["stop_source"] == "dead-man" and 500 < silence_ms < 600 and deadman_ms < 2000, (silence_ms, deadman_ms)
        assert m["result"]["log"] == "run_log-2.csv"
        assert read_run_log(folder / "run_log-2.csv")["phase"][-1] == "park"
        print(f"\nconsole browser test (emulator): stop {latency}; dead-man after {silence_ms:.0f} ms without "
              f"a heartbeat, {deadman_ms:.0f} ms after page.close()")
    finally:
        ctx.close()
        server.stop()
