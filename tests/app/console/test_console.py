"""The console as a front end of the pipeline and the record, through its ASGI app (no browser):
the designed session, the plan and the run are the pipeline's stages with the console's controls
(the stop, the live view) and what they make is in the record; a rig that is busy, absent or
faulted is named with what to do; an unreachable database is one line, never a trace."""
from __future__ import annotations

import json
import os
import shlex
import time

import pytest
from starlette.testclient import TestClient

import hil.rig
from ankle_ocp.app.cli import main as ankle_ocp_main
from ankle_ocp.app.console.server import build_app
from ankle_ocp.app.pipeline import RigSpec
from ankle_ocp.formats.runlog import read_run_log
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from hil.sim_rig import SimRig
from hil.stream import OPERATOR_STOP
from tests.app.console.conftest import AXES
from tests.app.console.test_security import PORT, ROM, _page, _post, make_console, open_visit



@pytest.fixture(autouse=True)
def patient_heartbeat(monkeypatch):
    """The dead-man's window widened to 5 s here: a test's heartbeat loop shares the process with the
    twin running in simulated time, so on a loaded machine a 0.5 s silence can be the test's own; the
    dead-man itself is tested with a real page (test_browser.py, test_browser_emulator.py)."""
    from ankle_ocp.app.console import lease, motion
    monkeypatch.setattr(lease, "DEADMAN_S", 5.0)
    monkeypatch.setattr(motion, "DEADMAN_S", 5.0)


PROTOCOL = {"rest_s": "1", "exercise": [{"kind": "dfpf", "df_deg": "10", "pf_deg": "12", "reps": "3",
                                         "max_speed_dps": "20"}]}


class Page:
    """One page of the console in a test: its CSRF token and page id, and the heartbeat a page's
    worker would send (the dead-man rule is always on)."""

    def __init__(self, console, client, path):
        self.c, self.client = console, client
        self.csrf, self.tab = _page(client, path)

    def post(self, path, **body):
        self.beat()                                  # (a planning or a save took the test longer than 0.5 s)
        return _post(self.client, path, self.csrf, {"tab": self.tab, **body})

    def beat(self):
        h = self.c.lease.holder(moving=self.c.runner.active)
        if h is not None:
            self.c.lease.beat(h.sid, self.tab)

    def follow(self, timeout_s=300.0, answer=True) -> dict:
        """The motion to its end: the heartbeat sent, the neutral confirmation answered; its last state."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.beat()
            m = self.client.get("/api/state").json()["motion"]
            if m["prompt"]:
                self.post("/api/answer", yes=answer)
            if not m["active"]:
                return m
            time.sleep(0.05)
        raise AssertionError(f"the motion did not end in {timeout_s:g} s")


def fast_console(tmp_path, **kw):
    """A console on the twin in simulated time (a test's rig; the command line's runs in real time)."""
    return make_console(tmp_path, rig=RigSpec("sim", AXES, sim_fast=True, state_dir=str(tmp_path / "state")), **kw)


@pytest.mark.slow
def test_the_visit_is_the_pipelines_session_plan_and_run_and_the_record_holds_it(tmp_path):
    c = fast_console(tmp_path)
    client = TestClient(build_app(c), base_url=f"http://127.0.0.1:{PORT}", raise_server_exceptions=False)
    with client:
        rec = c.record()
        n = open_visit(c, model=False)
        page = Page(c, client, f"/patients/P0001/visits/{n}")
        assert page.post("/api/lease").status_code == 200
        assert page.post("/api/plan", pid="P0001", visit=n, name="p1").status_code == 400     # no protocol, no model
        r = page.post("/api/session", pid="P0001", visit=n, duration_s="30", first_s="15")
        assert r.status_code == 200, r.text
        m = page.follow()
        assert m["state"] == "done" and "new visit 1: registered" in m["message"], m
        assert c.fanout.observed > 1000                        # the live view saw the acquisitions' ticks
        row = rec.visits("P0001")[0]
        files = set(rec.visit_files("P0001", 1))
        assert {"session_first.csv", "session_second.csv", "model.json"} <= files      # the session's stages
        assert row.acquisitions == len([f for f in files if f.startswith("session_")]) >= 2
        assert row.model is not None and max(row.model.ci95_deg) < 3.0
        html = client.get(f"/patients/P0001/visits/{n}").text
        assert "TTJ (DF/PF)" in html and 'href="/files/P0001/1/model.json"' in html and 'id="design"' in html
        # a protocol of the record, planned by the pipeline, run with the stop pressed, then run whole
        assert page.post("/api/protocol", pid="P0001", name="pumps", protocol=PROTOCOL).status_code == 200
        r = page.post("/api/plan", pid="P0001", visit=n, name="pumps")
        assert r.status_code == 200, r.text
        plan_id = r.json()["plan_id"]
        observe, plan_rows = c.fanout.observe, [0]

        def pressed(row):       # the stop button at the plan's 100th tick (the twin on simulated time is over
            observe(row)        # in under a second: a press from the test's own loop could land after its end)
            if row.phase == "plan":
                plan_rows[0] += 1
                if plan_rows[0] == 100:
                    c.runner.request_stop("button")
        c.fanout.observe = pressed
        assert page.post("/api/run", pid="P0001", visit=n, plan_id=plan_id).status_code == 200
        m = page.follow()
        c.fanout.observe = observe
        assert m["state"] == "stopped" and m["stop_source"] == "button" and m["stop_reason"] == OPERATOR_STOP, m
        assert m["soft_stop_began_at"] >= m["stop_requested_at"]
        runs = rec.visit_runs("P0001", 1)
        assert [(r.log_name, r.outcome, r.stop_reason) for r in runs] == [("run_log.csv", "stopped", OPERATOR_STOP)]
        log = read_run_log(c.work.folder("P0001", n) / "run_log.csv")
        assert log["phase"][-1] == "park" and "stop" in set(log["phase"])
        assert page.post("/api/run", pid="P0001", visit=n, plan_id=plan_id).status_code == 200
        m = page.follow()
        assert m["state"] == "done" and m["result"]["log"] == "run_log-2.csv", m
        assert m["result"]["registered"] == "patient P0001: visit 1: registered run_log.csv (version 2)", m
        runs = rec.visit_runs("P0001", 1)
        assert [(r.outcome, r.stop_reason) for r in runs] == [("stopped", OPERATOR_STOP), ("completed", None)]
        html = client.get(f"/patients/P0001/visits/{n}").text
        assert 'id="unrecorded"' not in html                   # both runs are in the record
        assert client.get("/files/P0001/1/run_log.csv").text.startswith("#")
        report = client.get("/reports/P0001/1")
        assert report.status_code == 200 and "<html" in report.text.lower()
        patient = client.get("/patients/P0001").text
        assert "data:image/svg+xml;base64," in patient and "Visit 1" in patient
        assert "Progress" in client.get("/patients/P0001/progress").text


def _planned_visit(c, client):
    """A visit of P0001 with its model in the record, planned from the page (registered): (page, visit, plan id)."""
    n = open_visit(c)
    page = Page(c, client, f"/patients/P0001/visits/{n}")
    assert page.post("/api/lease").status_code == 200
    assert page.post("/api/protocol", pid="P0001", name="pumps", protocol=PROTOCOL).status_code == 200
    r = page.post("/api/plan", pid="P0001", visit=n, name="pumps")
    assert r.status_code == 200 and r.json()["recorded_ok"], r.text
    assert "registered plan.csv" in r.json()["recorded"], r.text
    return page, n, r.json()["plan_id"]


def _refused_run(c, page, rec, pid, n, plan_id) -> str:
    """Run from the page, refused by the record before the rig opens: its message (nothing moved)."""
    observed = c.fanout.observed
    r = page.post("/api/run", pid=pid, visit=n, plan_id=plan_id)
    assert r.status_code == 200, r.text
    m = page.follow(60, answer=False)
    assert m["kind"] == "run" and m["state"] == "refused" and m["advice"].startswith("Nothing was moved. Plan again"), m
    assert m["ticks"] == 0 and c.fanout.observed == observed and m["prompt"] is None   # the rig was never opened
    assert not list(c.work.folder(pid, n).glob("run_log*")) and not any(v.runs for v in rec.visits(pid))
    return m["message"]


def test_a_rom_narrowed_in_the_record_after_planning_refuses_the_run_before_the_rig_opens(tmp_path):
    c = fast_console(tmp_path)
    with TestClient(build_app(c), base_url=f"http://127.0.0.1:{PORT}", raise_server_exceptions=False) as client:
        rec = c.record()
        page, n, plan_id = _planned_visit(c, client)
        # the ROM measured again, narrower than the plan's (DF 20 when planned), after the page planned
        rec.record_rom("P0001", Rom(8, 40, 30, 15))
        why = _refused_run(c, page, rec, "P0001", n, plan_id)
        assert ("DF 20 deg is wider than patient P0001's current ROM in the record (DF 8 deg" in why
                and "nothing was moved" in why), why
        assert c.fanout.observed == 0 and rec.visit_runs("P0001", n) == []
        # the page shows the refusal as its motion line (the state every page is sent)
        state = client.get("/api/state").json()
        assert state["motion"]["state"] == "refused" and "current ROM in the record" in state["motion"]["message"]


def test_another_patients_plan_and_an_older_models_plan_are_refused_by_the_record(tmp_path):
    c = fast_console(tmp_path)
    with TestClient(build_app(c), base_url=f"http://127.0.0.1:{PORT}", raise_server_exceptions=False) as client:
        rec = c.record()
        page, n, plan_id = _planned_visit(c, client)
        # P0001's plan, model and summary copied into a visit of P0002 (the same foot and ROM)
        m2 = open_visit(c, "P0002", model=False)
        for name in ("plan.csv", "plan.summary.json", "model.json"):
            (c.work.folder("P0002", m2) / name).write_bytes((c.work.folder("P0001", n) / name).read_bytes())
        why = _refused_run(c, page, rec, "P0002", m2, plan_id)
        assert "this plan was made for patient P0001, not for P0002" in why, why
        # a later visit of P0001 identified another model: the plan of visit 1 is for an older model
        n2 = c.work.new("P0001", [v.number for v in rec.visits("P0001")])
        later = c.work.folder("P0001", n2)
        PatientModel(AXES[0] + 1.5, AXES[1], AXES[2], AXES[3], side="right", extra={"patient_id": "P0001"}).save(
            later / "model.json")
        assert rec.register_session_folder("P0001", later).visit == n2
        why = _refused_run(c, page, rec, "P0001", n, plan_id)
        assert f"is not patient P0001's latest accepted one (model.json of visit {n2})" in why, why


def test_a_visit_on_the_patients_latest_model_is_a_visit_of_its_own_in_the_record(tmp_path):
    """Week 3 without a new session: the visit takes the patient's latest model, and its plan and runs
    are that visit's in the record (its dose is today's), not the visit that identified the model."""
    c = fast_console(tmp_path)
    with TestClient(build_app(c), base_url=f"http://127.0.0.1:{PORT}", raise_server_exceptions=False) as client:
        rec = c.record()
        first = open_visit(c)                                 # visit 1: identified (the designed session's model)
        for week in (2, 3):
            n = open_visit(c, model=False)
            page = Page(c, client, f"/patients/P0001/visits/{n}")
            r = client.post(f"/patients/P0001/visits/{n}/use-latest-model", data={"csrf": page.csrf},
                            headers={"Origin": f"http://127.0.0.1:{PORT}"}, follow_redirects=False)
            assert r.status_code == 303 and r.headers["location"] == f"/patients/P0001/visits/{week}", r.text
            visits = rec.visits("P0001")
            assert [v.number for v in visits] == list(range(1, week + 1))
            carried = PatientModel.load(c.work.folder("P0001", week) / "model.json")
            assert carried.extra["carried_over"]["from_visit"] == first
            assert page.post("/api/lease").status_code == 200
            if week == 2:
                assert page.post("/api/protocol", pid="P0001", name="pumps", protocol=PROTOCOL).status_code == 200
            r = page.post("/api/plan", pid="P0001", visit=week, name="pumps")
            assert r.status_code == 200 and f"visit {week}: registered plan.csv" in r.json()["recorded"], r.text
            assert page.post("/api/run", pid="P0001", visit=week, plan_id=r.json()["plan_id"]).status_code == 200
            m = page.follow()
            assert m["state"] == "done" and f"visit {week}" in m["result"]["registered"], m
            assert page.post("/api/lease/release").status_code in (200, 404)
        assert [len(rec.visit_runs("P0001", k)) for k in (1, 2, 3)] == [0, 1, 1]
        r = client.post("/patients/P0001/visits/3/use-latest-model", data={"csrf": page.csrf},
                        headers={"Origin": f"http://127.0.0.1:{PORT}"})
        assert r.status_code == 400 and "has a model already" in r.text


def test_a_run_the_record_cannot_register_is_kept_and_said_in_one_line(tmp_path, monkeypatch):
    from ankle_ocp.app.record.api import Record
    from ankle_ocp.app.record.db import Unreachable
    c = fast_console(tmp_path)
    with TestClient(build_app(c), base_url=f"http://127.0.0.1:{PORT}", raise_server_exceptions=False) as client:
        rec = c.record()
        page, n, plan_id = _planned_visit(c, client)

        def gone(self, *a, **k):
            raise Unreachable("cannot reach the database server at host db.clinic, port 5432")
        monkeypatch.setattr(Record, "register_run", gone)     # the record goes away during the run
        assert page.post("/api/run", pid="P0001", visit=n, plan_id=plan_id).status_code == 200
        m = page.follow()
        assert m["state"] == "done" and "registered" not in m["result"], (m["stop_reason"], m)   # the run itself stands
        assert m["advice"].startswith("the run not registered for patient P0001: cannot reach the database server"), m
        assert "ankle-ocp db import" in m["advice"] and "\n" not in m["advice"], m
        assert len(read_run_log(c.work.folder("P0001", n) / "run_log.csv")["phase"]) > 1000     # the whole run kept
        assert rec.visit_runs("P0001", n) == []
        html = client.get(f"/patients/P0001/visits/{n}").text
        assert 'id="unrecorded"' in html and "run_log.csv" in html                   # listed as not in the record
        assert page.post("/api/run", pid="P0001", visit=n, plan_id=plan_id).status_code == 200
        m = page.follow()                                     # a second run, not registered either: run_log-2.csv
        assert m["state"] == "done" and m["result"]["log"] == "run_log-2.csv" and "db import" in m["advice"], m
        monkeypatch.undo()                                    # the record is back: the advice's command, as typed
        command = shlex.split(m["advice"].split("(register them with: ", 1)[1].rstrip(")"))
        assert command[:3] == ["ankle-ocp", "db", "import"], command
        assert ankle_ocp_main(command[1:]) == 0
        runs = rec.visit_runs("P0001", n)
        assert len(runs) == 2 and all(r.outcome == "completed" for r in runs), runs
        html = client.get(f"/patients/P0001/visits/{n}").text
        assert 'id="unrecorded"' not in html                  # both logs are in the record now


def test_a_visit_the_record_numbered_otherwise_takes_its_number_or_says_why_not(tmp_path):
    from ankle_ocp.app.console.server import _recorded
    from ankle_ocp.app.pipeline import Recorded
    from ankle_ocp.app.record.api import Registration
    c = make_console(tmp_path)
    c.work.ensure()
    for n in (1, 3):
        (c.work.root / "P0001" / f"visit-{n}").mkdir(parents=True)
    said = _recorded(c, "P0001", 3, Recorded(Registration("P0001", 2, True, ["model.json"])))
    assert said == {"registered": "patient P0001: new visit 2: registered model.json"} and c.work.numbers("P0001") == [1, 2]
    said = _recorded(c, "P0001", 2, Recorded(Registration("P0001", 1, True, ["model.json"])))   # visit-1 is here
    assert said["registered"].endswith("new visit 1: registered model.json") and c.work.numbers("P0001") == [1, 2]
    assert "already has a folder of that number" in said["advice"], said
    said = _recorded(c, "P0001", 2, Recorded(None, "the session not registered for patient P0001: gone", 3))
    assert said == {"advice": "the session not registered for patient P0001: gone"}


def _check(c, client, timeout_s=60.0) -> dict:
    """Check the rig (reconnect) from a page, which then lets go of the rig."""
    page = Page(c, client, "/patients")
    assert page.post("/api/lease").status_code == 200
    r = page.post("/api/check")
    assert r.status_code == 200, r.text
    m = page.follow(timeout_s)
    assert page.post("/api/lease/release").status_code == 200
    return m


def test_a_busy_absent_or_faulted_rig_is_named_with_what_to_do(tmp_path, monkeypatch):
    import serial
    # busy: another program holds the serial port (the port lock of every serial back-end)
    master, slave = os.openpty()
    port = os.ttyname(slave)
    holder = serial.Serial(port, exclusive=True)
    try:
        c = make_console(tmp_path / "busy", rig=RigSpec(port, state_dir=str(tmp_path / "state")))
        with TestClient(build_app(c), base_url=f"http://127.0.0.1:{PORT}") as client:
            m = _check(c, client)
            assert m["state"] == "failed" and m["rig_problem"] == "busy" and "busy" in m["message"], m
            assert f"this process {os.getpid()}" in m["message"] and "Check the rig" in m["advice"]
            open_visit(c, model=False)
            page = Page(c, client, "/patients/P0001/visits/1")
            assert page.post("/api/lease").status_code == 200
            assert page.post("/api/home", pid="P0001").status_code == 200
            m = page.follow()
            assert m["kind"] == "home" and m["rig_problem"] == "busy", m                  # homing is refused the same way, nothing moved
    finally:
        holder.close()
        os.close(master)
        os.close(slave)
    # absent: the board unplugged (no such port)
    c = make_console(tmp_path / "absent", rig=RigSpec("/dev/ttyACM-unplugged", state_dir=str(tmp_path / "state")))
    with TestClient(build_app(c), base_url=f"http://127.0.0.1:{PORT}") as client:
        m = _check(c, client)
        assert m["state"] == "refused" and m["rig_problem"] == "absent" and "no such serial port" in m["message"], m
        assert "cable" in m["advice"] and "Check the rig" in m["advice"]
    # faulted: the patient's stop button is pressed on the rig

    def pressed(spec, sim_axes=None, **kw):
        r = SimRig(sim_axes=sim_axes, **kw)
        r.set_button(True)
        return r
    monkeypatch.setattr(hil.rig, "open_rig", pressed)
    c = fast_console(tmp_path / "faulted")
    with TestClient(build_app(c), base_url=f"http://127.0.0.1:{PORT}") as client:
        m = _check(c, client)
        assert m["state"] == "stopped" and m["rig_problem"] == "faulted" and "stop_button" in m["message"], m
        assert "Home" in m["advice"]
        n = open_visit(c)
        page = Page(c, client, f"/patients/P0001/visits/{n}")
        assert page.post("/api/lease").status_code == 200
        assert page.post("/api/home", pid="P0001").status_code == 200
        m = page.follow()
        assert m["kind"] == "home" and m["state"] == "failed" and m["rig_problem"] == "faulted" and "button_open" in m["message"], m
        html = client.get(f"/patients/P0001/visits/{n}").text
        assert 'id="rig-problem"' in html and 'id="problem-home"' in html and 'id="problem-check"' in html


def test_an_unreachable_database_is_one_line_and_no_trace(tmp_path):
    from tests.app.record.conftest import _free_port, new_pg_database, postgres_server
    # a server that is not there (a wrong --db, the clinic's server down when the console starts)
    c = make_console(tmp_path / "none", db=f"postgresql://postgres@127.0.0.1:{_free_port()}/clinic")
    with TestClient(build_app(c), base_url=f"http://127.0.0.1:{PORT}", raise_server_exceptions=False) as client:
        for path in ("/patients", "/patients/P0001"):
            r = client.get(path)
            assert r.status_code == 503 and "cannot reach the database server at host 127.0.0.1" in r.text, path
            assert "Traceback" not in r.text and "sqlalchemy" not in r.text.lower() and "File \"" not in r.text
            assert r.text.count('class="error"') == 1
        r = client.get("/api/state")
        assert r.status_code == 200                           # the rig's state needs no database: the stop stays
    # the database goes away while the console is up
    with postgres_server() as server:
        url = new_pg_database(server)
        c = make_console(tmp_path / "pg", db=url)
        client = TestClient(build_app(c), base_url=f"http://127.0.0.1:{PORT}", raise_server_exceptions=False)
        client.__enter__()
        c.record().add_patient("P0001", "right", rom=ROM)
        assert "P0001" in client.get("/patients").text
        csrf, _ = _page(client, "/patients")
    try:                                                      # the server is stopped now
        r = client.get("/patients")
        assert r.status_code == 503 and "cannot reach the database server" in r.text and "Traceback" not in r.text
        assert "The patient record cannot be reached" in r.text and r.text.count('class="error"') == 1
        r = _post(client, "/api/protocol", csrf, {"pid": "P0001", "name": "p", "protocol": PROTOCOL})
        assert r.status_code == 503 and "cannot reach the database server" in r.json()["error"]
        assert "Traceback" not in r.text
        r = _post(client, "/api/stop", csrf, {})                  # the stop needs no database
        assert r.status_code == 200 and r.json()["stopping"] is False
    finally:
        client.__exit__(None, None, None)


def test_the_console_and_a_command_line_run_cannot_drive_one_rig(tmp_path, emulator_built):
    """One serial rig (the real firmware under simavr, on its pseudo-terminal): while the console
    runs a plan, ``ankle-ocp run`` on the same port is refused (the port lock), and while the command
    line runs, the console is told the rig is busy; both keep the rig's zero in one state folder."""
    import subprocess
    import sys
    from hil.emulator_rig import EmulatorRig
    emu = EmulatorRig(build=False)
    port = emu.start()
    state = tmp_path / "state"
    try:
        c = make_console(tmp_path, rig=RigSpec(port, state_dir=str(state)))
        with TestClient(build_app(c), base_url=f"http://127.0.0.1:{PORT}") as client:
            n = open_visit(c)
            page = Page(c, client, f"/patients/P0001/visits/{n}")
            assert page.post("/api/lease").status_code == 200
            assert page.post("/api/home", pid="P0001").status_code == 200
            m = page.follow(60)
            assert m["kind"] == "home" and m["state"] == "done", m
            assert len(list(state.glob("*.json"))) == 1                # the confirmed zero, where `run` looks for it
            # long enough (~30 s) that the console still drives when the command line has started on a slow machine,
            # and slow: a plain serial rig paces on the wall clock, faster than a slowed emulator's time (H58)
            longer = {**PROTOCOL, "exercise": [{**PROTOCOL["exercise"][0], "reps": "4", "max_speed_dps": "10"}]}
            assert page.post("/api/protocol", pid="P0001", name="pumps", protocol=longer).status_code == 200
            r = page.post("/api/plan", pid="P0001", visit=n, name="pumps")
            plan_id = r.json()["plan_id"]
            folder = c.work.folder("P0001", n)
            cli = [sys.executable, "-m", "ankle_ocp", "run", str(folder / "plan.csv"), "--rig", port,
                   "--state-dir", str(state), "--log", str(tmp_path / "cli_log.csv")]
            # the console drives: the command line is refused, nothing it logs
            assert page.post("/api/run", pid="P0001", visit=n, plan_id=plan_id).status_code == 200
            deadline = time.monotonic() + 60
            while client.get("/api/state").json()["motion"]["ticks"] < 100 and time.monotonic() < deadline:
                page.beat()
                time.sleep(0.05)

            def beat_while(proc):
                while proc.poll() is None:
                    page.beat()
                    time.sleep(0.05)
            proc = subprocess.Popen(cli, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            beat_while(proc)
            out, err = proc.communicate()
            assert proc.returncode == 3 and "busy" in err and port in err and "Traceback" not in err, (out, err)
            assert not (tmp_path / "cli_log.csv").exists() or "plan" not in (tmp_path / "cli_log.csv").read_text()
            m = page.follow(120)
            assert m["state"] == "done", json.dumps(m)                 # the console's run was not disturbed
            # the command line drives: the console is told the rig is busy
            proc = subprocess.Popen(cli + ["--force"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                deadline = time.monotonic() + 60
                while (not (tmp_path / "cli_log.csv").exists() or (tmp_path / "cli_log.csv").stat().st_size < 2000) \
                        and time.monotonic() < deadline and proc.poll() is None:
                    time.sleep(0.1)
                assert proc.poll() is None, proc.communicate()
                assert page.post("/api/check").status_code == 200
                m = page.follow(30)
                assert m["kind"] == "check" and m["rig_problem"] == "busy" and "busy" in m["message"], m
            finally:
                out, err = proc.communicate(timeout=120)
            assert proc.returncode == 0, err
    finally:
        emu.close()
