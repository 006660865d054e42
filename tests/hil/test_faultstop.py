"""Issue #18: every fault while the rig moves takes the one soft-stop path (hil/faultstop.py):
SIGTERM, SIGHUP, a full disk, an exception in the loop. The motors ramp down (no e-stop), the rig
goes back to neutral, the summary says what happened, one line on stderr, every row written before
is kept whole, and the file ends with its completion marker when it could be written."""
from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ankle_ocp.faults import FAULT_ESTOP
from ankle_ocp.formats import csvtext
from ankle_ocp.formats.runlog import read_run_log
from ankle_ocp.formats.session import read_session
from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parents[2]


def _disk_of(monkeypatch, budget: int, name: str, after_header: bool = False):
    """A disk with ``budget`` bytes free for files named ``name`` (os.write through the RowFile hook;
    ``after_header``: free after the file's first write): a write that does not fit writes what
    fits, as a real full disk does, then fails with ENOSPC."""
    real = csvtext.os_write
    used = {"n": 0, "first": after_header}

    def write(fd, data):
        if not os.readlink(f"/proc/self/fd/{fd}").endswith(name):
            return real(fd, data)
        if used["first"]:
            used["first"] = False
            return real(fd, data)
        room = budget - used["n"]
        if room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        k = real(fd, bytes(data[:room]))
        used["n"] += k
        return k

    monkeypatch.setattr(csvtext, "os_write", write)


def _assert_soft_stop(log: Path, made) -> tuple:
    lg = read_run_log(log)
    phase = np.array(lg["phase"])
    assert (phase == "plan").sum() > 50 and (phase == "stop").sum() > 5
    assert int(np.max(lg["fault"])) & FAULT_ESTOP == 0                     # no e-stop
    stop = np.nonzero(phase == "stop")[0]
    cmd = np.column_stack([lg["psi_cmd_deg"], lg["theta_cmd_deg"]])[stop[0] - 3:stop[-1] + 1]
    speed = np.abs(np.diff(cmd, axis=0)).max(axis=1) / 0.01
    assert speed[-1] < 0.1 and speed[:3].max() > 1.0                         # ramped down from motion
    assert np.abs(np.diff(cmd, 2, axis=0)).max() / 0.01 ** 2 <= 60 * 1.1       # jerk-limited
    if made:
        rig = made[0]
        assert not rig.enabled and not rig.fault & FAULT_ESTOP
        tr = rig.truth()
        assert abs(tr["psi"]) < 0.6 and abs(tr["theta"]) < 0.6                 # back at neutral
    return lg, phase


@pytest.mark.parametrize("sig,code,word", [(signal.SIGTERM, 143, "SIGTERM"), (signal.SIGHUP, 3, "SIGHUP")])
def test_signal_mid_run_soft_stops(plan_files, tmp_path, capsys, fast_rig, sig, code, word):  # noqa: F811
    plan_path, _ = plan_files
    made, events = fast_rig
    events.append((2.0, lambda r: os.kill(os.getpid(), sig)))
    log = tmp_path / "log.csv"
    rc, out, err = run_cli(["run", plan_path, "--rig", "sim", "--log", log], capsys)
    assert rc == code and word in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    lg, _ = _assert_soft_stop(log, made)
    assert any(word in c for c in lg.comments) and lg.comments[-1].startswith("complete:")
    assert f"stopped: terminated by {word}" in out
    assert signal.getsignal(sig) in (signal.SIG_DFL, signal.default_int_handler, None) or callable(signal.getsignal(sig))


def test_disk_full_mid_run_soft_stops_keeps_whole_rows(plan_files, tmp_path, capsys, fast_rig, monkeypatch):  # noqa: F811
    plan_path, _ = plan_files
    made, _ = fast_rig
    _disk_of(monkeypatch, 64 * 1024, "log.csv")
    log = tmp_path / "log.csv"
    rc, out, err = run_cli(["run", plan_path, "--rig", "sim", "--log", log], capsys)
    assert rc == 3 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "No space left on device" in err and "soft stop done" in err
    text = log.read_text()
    assert text.endswith("\n") and 60 * 1024 < len(text) <= 64 * 1024          # whole rows only, all kept
    lg = read_run_log(log)                                                     # readable, no partial row
    assert len(lg) > 100 and not lg.comments[-1].startswith("complete:")       # no room for the marker
    rig = made[0]
    assert not rig.enabled and not rig.fault & FAULT_ESTOP                     # soft stop, no e-stop
    assert abs(rig.truth()["psi"]) < 0.6 and abs(rig.truth()["theta"]) < 0.6   # parked at neutral
    assert "I/O" in out or "No space" in out                                   # the summary says why


def test_disk_full_before_anything_is_written_leaves_no_file(plan_files, tmp_path, capsys, fast_rig, monkeypatch):  # noqa: F811
    plan_path, _ = plan_files
    _disk_of(monkeypatch, 0, "log.csv")
    log = tmp_path / "log.csv"
    rc, _, err = run_cli(["run", plan_path, "--rig", "sim", "--log", log], capsys)
    assert rc == 3 and "nothing was written" in err and len(err.strip().splitlines()) == 1
    assert not log.exists()


def test_disk_full_mid_acquisition_keeps_whole_samples(tmp_path, capsys, fast_rig, monkeypatch):
    made, _ = fast_rig
    out = tmp_path / "s.csv"
    _disk_of(monkeypatch, 2 * 40 + 17, "s.csv", after_header=True)      # room for 2 rows and a bit
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--out", out], capsys)
    assert rc == 3 and "No space left on device" in err and len(err.strip().splitlines()) == 1
    text = out.read_text()
    assert text.endswith("\n")
    s = read_session(out)                         # every row whole
    assert s.n == 2 and s.warnings == []
    assert not made[0].fault & FAULT_ESTOP and not made[0].enabled
    rc, _, err = run_cli(["identify", out, "--out", tmp_path / "m.json"], capsys)
    assert rc == 2 and "only 2 sample(s)" in err and "s.csv" in err    # too few to identify, and says so
    assert len(err.strip().splitlines()) == 1


def test_sigterm_mid_acquisition_keeps_the_samples_and_marks_them(tmp_path, capsys, fast_rig):
    made, events = fast_rig
    events.append((6.0, lambda r: os.kill(os.getpid(), signal.SIGTERM)))
    out = tmp_path / "s.csv"
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--out", out], capsys)
    assert rc == 143 and "SIGTERM" in one_line(err)
    s = read_session(out)
    assert 1 <= s.n < 16 and s.header.stopped and "SIGTERM" in s.header.stopped and s.header.complete == s.n
    rig = made[0]
    assert not rig.enabled and not rig.fault & FAULT_ESTOP
    assert abs(rig.truth()["psi"]) < 0.6 and abs(rig.truth()["theta"]) < 0.6     # back at neutral


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_acquire_on_a_full_disk_leaves_no_file(tmp_path, capsys, fast_rig, monkeypatch):
    made, _ = fast_rig
    _disk_of(monkeypatch, 0, "s.csv")
    out = tmp_path / "s.csv"
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--out", out], capsys)
    assert rc == 3 and "nothing was written" in one_line(err) and not out.exists()
    assert not made[0].enabled                                  # nothing moved


def test_acquire_marks_the_session_complete(tmp_path, capsys, fast_rig):
    out = tmp_path / "s.csv"
    rc, _, _ = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--out", out], capsys)
    assert rc == 0
    assert out.read_text().splitlines()[-1] == "# complete: 16 samples"


def test_sigterm_to_a_run_subprocess(plan_files, tmp_path):  # noqa: F811
    """The real thing: a `run` process on the real-time twin gets SIGTERM 1.5 s into the plan."""
    plan_path, _ = plan_files
    log = tmp_path / "log.csv"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "ankle_ocp", "run", str(plan_path), "--rig", "sim", "--home", "--confirm",
                          "--log", str(log)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 60 and not (log.exists() and log.read_text().count(",plan,") >= 150):
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 143, err
    assert len(err.strip().splitlines()) == 1 and "SIGTERM" in err and "Traceback" not in err
    assert "stopped: terminated by SIGTERM" in out
    _assert_soft_stop(log, None)


def test_sigterm_mid_run_on_the_emulator(plan_files, tmp_path, capsys, emulator_built):  # noqa: F811
    """The real firmware (simavr): SIGTERM 2.5 s into a run soft-stops it, no e-stop, exit 143."""
    import threading

    plan_path, _ = plan_files
    log = tmp_path / "log.csv"
    stop = threading.Event()

    def arm(path=log):              # SIGTERM once 1.5 s of the plan have run (the gimbals are moving)
        while not stop.is_set():
            if path.exists() and path.read_text().count(",plan,") >= 150:
                os.kill(os.getpid(), signal.SIGTERM)
                return
            time.sleep(0.02)

    watcher = threading.Thread(target=arm, daemon=True)
    watcher.start()
    try:
        rc, out, err = run_cli(["run", plan_path, "--rig", "emulator", "--home", "--confirm", "--log", log], capsys)
    finally:
        stop.set()
    assert rc == 143 and "SIGTERM" in err and len(err.strip().splitlines()) == 1, err
    lg, phase = _assert_soft_stop(log, None)
    assert lg.comments[-1].startswith("complete:")


def _on_a_real_full_disk(tmp_path: Path, size: str, args: list[str]) -> tuple[subprocess.CompletedProcess, Path]:
    """Run ``ankle-ocp ARGS`` (``--rig sim``, simulated clock) with the folder ``DISK`` (written as that
    word in ARGS) a real tmpfs of ``size`` in a mount namespace of its own; what it wrote is copied to
    the returned folder. Root mounts directly; another user maps itself to root in a user namespace."""
    if shutil.which("unshare") is None:
        pytest.skip("util-linux unshare is not installed")
    ns = ["unshare", "--mount"] + ([] if os.geteuid() == 0 else ["--map-root-user"])
    probe = subprocess.run(ns + ["sh", "-c", "mount -t tmpfs -o size=4k tmpfs /mnt"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {probe.stderr.decode().strip()}")
    disk, kept = tmp_path / "disk", tmp_path / "kept"
    disk.mkdir()
    kept.mkdir()
    script = ('mount -t tmpfs -o size="$1" tmpfs "$2" || exit 99; shift 3; "$@"; rc=$?; '
              'cp -a "$0"/. "$KEPT"/ 2>/dev/null; exit $rc')
    argv = [str(disk) if a == "DISK" else str(a).replace("DISK/", f"{disk}/") for a in args]
    env = dict(os.environ, PYTHONPATH=str(ROOT), KEPT=str(kept))
    proc = subprocess.run(ns + ["sh", "-c", script, str(disk), size, str(disk), "--",
                                sys.executable, "-m", "tests.sim_cli", *argv],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode != 99, proc.stderr
    return proc, kept


def test_run_on_a_real_full_tmpfs_soft_stops_and_keeps_whole_rows(plan_files, tmp_path):  # noqa: F811
    """The issue's case on a real file system: a 64 KiB tmpfs fills up while `run` writes its log."""
    plan_path, _ = plan_files
    proc, kept = _on_a_real_full_disk(tmp_path, "64k", ["run", plan_path, "--rig", "sim", "--log", "DISK/log.csv"])
    err = proc.stderr
    assert proc.returncode == 3 and "No space left on device" in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1 and "soft stop done" in err
    text = (kept / "log.csv").read_text()
    assert text.endswith("\n") and 48 * 1024 < len(text) <= 64 * 1024       # whole rows, the disk's worth
    lg = read_run_log(kept / "log.csv")
    assert len(lg) > 100 and (np.array(lg["phase"]) == "plan").sum() > 100


def test_acquire_on_a_real_full_tmpfs_keeps_whole_samples(tmp_path):
    """A one-page (4 KiB) tmpfs fills up during a 100-pose acquisition: every row written is whole and
    `identify` reads them (or says why it cannot), never a cut-off last row."""
    proc, kept = _on_a_real_full_disk(tmp_path, "4k", ["acquire", "--no-envelope", "--rig", "sim", "--pattern", "grid:15:10",
                                                       "--out", "DISK/s.csv"])
    err = proc.stderr
    assert proc.returncode == 3 and "No space left on device" in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1
    text = (kept / "s.csv").read_text()
    assert text.endswith("\n") and len(text) <= 4096
    s = read_session(kept / "s.csv")
    assert 20 <= s.n < 100 and s.warnings == []
