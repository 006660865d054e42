"""Fixtures of the console's tests: a console server in a subprocess (``ankle-ocp serve``) with its
record (SQLite) and folder of visits in the test's folder, a visit whose model is the twin's
hidden patient, and Debian's chromium driven by Playwright (skipped, never passed, when no browser
can start)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ankle_ocp.app.pipeline import PatientRef, PlanRequest, RecordRef, plan
from ankle_ocp.app.workflow import protocol_text
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from trajectories.protocol import Protocol

CHROMIUM = os.environ.get("ANKLE_OCP_CHROMIUM", "/usr/bin/chromium")
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--no-first-run"]
#: the twin's and the emulator's default hidden patient: the visit's model (as a session would identify it)
AXES = (10.0, 79.0, 42.0, 22.0)
SHOTS = Path(__file__).resolve().parents[3] / "build" / "console-screenshots"


class Server:
    def __init__(self, proc: subprocess.Popen, url: str, work: Path, state: Path, db: str, err: Path):
        self.proc, self.url, self.work, self.state, self.db, self.err = proc, url, work, state, db, err

    def record(self):
        """The server's record, opened from the test (SQLite in WAL: both may use it at once)."""
        from ankle_ocp.app.record import open_record
        return open_record(self.db)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


def start_server(tmp: Path, rig: str = "sim", bind: str = "127.0.0.1:0", extra: list[str] | None = None,
                 db: str | None = None) -> Server:
    work, state = tmp / "work", tmp / "state"
    db = db or str(tmp / "record" / "record.sqlite")
    out, err = tmp / "serve.out", tmp / "serve.err"
    cmd = [sys.executable, "-m", "ankle_ocp", "serve", "--rig", rig, "--bind", bind, "--db", db, "--work", str(work),
           "--state-dir", str(state)] + list(extra or [])
    proc = subprocess.Popen(cmd, stdout=open(out, "w"), stderr=open(err, "w"), start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        text = out.read_text()
        if "://" in text:
            scheme, rest = text.split("://", 1)
            scheme = scheme.split()[-1]
            return Server(proc, f"{scheme}://" + rest.split()[0].split("/", 1)[0] + "/", work, state, db, err)
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"ankle-ocp serve did not start: {err.read_text()[-2000:]}")


@pytest.fixture
def server(tmp_path):
    s = start_server(tmp_path)
    yield s
    s.stop()


def write_visit_model(work: Path, pid: str, visit: int, side: str = "right") -> Path:
    """Visit ``visit``'s model.json in the console's folder of visits, as the designed session
    (``ankle-ocp session --out WORK/PID/visit-N``) would leave it: the twin's hidden patient."""
    p = work / pid / f"visit-{visit}" / "model.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    PatientModel(*AXES, side=side, extra={"patient_id": pid}).save(p)
    return p


@pytest.fixture(scope="session")
def chromium():
    """A Playwright chromium (Debian's, through executable_path), or the test is skipped."""
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no browser: {CHROMIUM} is missing (make test installs Debian's chromium when root)")
    try:
        from playwright.sync_api import sync_playwright  # local import: only the browser tests need Playwright
    except ImportError:
        pytest.skip("playwright is not installed")
    pw = sync_playwright().start()
    try:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=BROWSER_ARGS)
    except Exception as exc:                    # noqa: BLE001 - any launch failure means: no browser here
        pw.stop()
        pytest.skip(f"chromium did not start: {exc}")
    yield browser
    browser.close()
    pw.stop()


def shot(page, name: str, full_page: bool = True) -> Path:
    """A screenshot for a person to look at (build/console-screenshots/NAME.png): the whole page,
    or (``full_page=False``, while the live view redraws 20 times a second and a whole-page shot
    would not settle) what the screen shows at the top of the page."""
    SHOTS.mkdir(parents=True, exist_ok=True)
    path = SHOTS / f"{name}.png"
    page.evaluate("window.scrollTo(0, 0)")           # the sticky header and stop bar where a person sees them
    page.screenshot(path=str(path), full_page=full_page, timeout=60000)
    return path


def prepare_visit(tmp: Path, protocol: dict, pid: str = "P0007", name: str = "pumps") -> tuple[str, Path]:
    """A patient of a new record (in ``tmp/record``) with an open visit in ``tmp/work``: its model
    (the twin's and the emulator's hidden patient), a saved protocol and its plan, as the console's
    visit page leaves them (the model registered as visit 1, the plan registered for the patient).
    Returns (the record's URL, the visit's folder)."""
    from ankle_ocp.app.record import open_record  # local import: SQLAlchemy, only for the tests that need a record
    db = str(tmp / "record" / "record.sqlite")
    with open_record(db) as rec:
        r = protocol["rom_deg"]
        rec.add_patient(pid, "right", rom=Rom(r["df"], r["pf"], r["inv"], r["ev"]))
        folder = write_visit_model(tmp / "work", pid, 1).parent
        rec.register_session_folder(pid, folder)
        rec.save_protocol(pid, name, protocol_text(Protocol.from_dict(protocol), ["test"]))
        proto = rec.protocol_path(pid, name)
    res = plan(PlanRequest(folder, out=str(folder) + "/", protocol=proto, patient=PatientRef(pid, RecordRef(db))))
    assert res.recorded is not None and res.recorded.ok, res.recorded
    return db, folder
