"""Fixtures of the console's tests: a console server in a subprocess (``ankle-ocp serve``), a
patient with a visit whose model is the twin's hidden patient, and Debian's chromium driven by
Playwright (skipped, never passed, when no browser can start)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ankle_ocp.model import PatientModel

CHROMIUM = os.environ.get("ANKLE_OCP_CHROMIUM", "/usr/bin/chromium")
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--no-first-run"]
#: the twin's and the emulator's default hidden patient: the visit's model (as a session would identify it)
AXES = (10.0, 79.0, 42.0, 22.0)
SHOTS = Path(__file__).resolve().parents[3] / "build" / "console-screenshots"


class Server:
    def __init__(self, proc: subprocess.Popen, url: str, store: Path, state: Path, err: Path):
        self.proc, self.url, self.store, self.state, self.err = proc, url, store, state, err

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


def start_server(tmp: Path, rig: str = "sim", bind: str = "127.0.0.1:0", extra: list[str] | None = None) -> Server:
    store, state = tmp / "store", tmp / "state"
    out, err = tmp / "serve.out", tmp / "serve.err"
    cmd = [sys.executable, "-m", "ankle_ocp", "serve", "--rig", rig, "--bind", bind, "--store", str(store),
           "--state-dir", str(state)] + list(extra or [])
    proc = subprocess.Popen(cmd, stdout=open(out, "w"), stderr=open(err, "w"), start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        text = out.read_text()
        if "http://" in text:
            url = text.split("http://", 1)[1].split()[0]
            return Server(proc, "http://" + url.split("/", 1)[0] + "/", store, state, err)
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


def write_visit_model(store: Path, pid: str, visit: int, side: str = "right") -> Path:
    """The visit's model.json, as ``ankle-ocp session --out STORE/PID/visit-N`` would leave it."""
    p = store / pid / f"visit-{visit}" / "model.json"
    PatientModel(*AXES, side=side).save(p)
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


def shot(page, name: str) -> Path:
    """A full-page screenshot for a person to look at (build/console-screenshots/NAME.png)."""
    SHOTS.mkdir(parents=True, exist_ok=True)
    path = SHOTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path

