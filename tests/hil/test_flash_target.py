"""`make -C hil flash`: a wrong or missing PORT fails at once, in one line, without avrdude.

No board is needed. A fake ``avrdude`` first on PATH records any call, so "avrdude was not run" is
checked directly as well as by its output. ``BUILD`` points into tmp_path so nothing here touches
the shared hil/build (the port is checked before deps and the build, so nothing is built at all).
"""
from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

HIL = Path(__file__).resolve().parents[2] / "hil"


def _fake_avrdude(tmp_path: Path) -> tuple[dict, Path]:
    bindir = tmp_path / "bin"
    bindir.mkdir()
    marker = tmp_path / "avrdude_called"
    fake = bindir / "avrdude"
    fake.write_text(f"#!/bin/sh\necho called >> '{marker}'\necho 'avrdude: fake'\nexit 0\n")
    fake.chmod(0o755)
    env = dict(os.environ)
    env.pop("PORT", None)             # an environment PORT would be taken as the port
    env.pop("MAKEFLAGS", None)
    env["PATH"] = f"{bindir}{os.pathsep}{env.get('PATH', '')}"
    return env, marker


def _our_lines(text: str) -> list[str]:
    """Output lines other than make's own ("make: Entering directory", "make: *** [...] Error 1")."""
    return [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("make")]


def _flash(tmp_path: Path, *extra: str):
    env, marker = _fake_avrdude(tmp_path)
    t0 = time.monotonic()
    proc = subprocess.run(["make", "-C", str(HIL), "flash", f"BUILD={tmp_path / 'build'}", *extra],
                          capture_output=True, text=True, timeout=60, env=env)
    return proc, time.monotonic() - t0, marker


def _ports_here() -> list[str]:
    return sorted(str(p) for pat in ("ttyACM*", "ttyUSB*") for p in Path("/dev").glob(pat))


def _check_one_line_refusal(proc, elapsed, marker, tmp_path, expect: str):
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0, out
    assert elapsed < 20, f"took {elapsed:.1f} s"
    lines = _our_lines(out)
    assert len(lines) == 1, out
    line = lines[0]
    assert expect in line, line
    assert "PORT=" in line                                  # how to pass the port
    ports = _ports_here()
    if ports:
        assert all(p in line for p in ports), line
    else:
        assert "none found" in line, line
    assert "avrdude:" not in out
    assert not marker.exists(), "avrdude was called"
    assert not (tmp_path / "build").exists(), "the build ran before the port check"


def test_flash_to_a_missing_port_fails_at_once_in_one_line(tmp_path):
    proc, elapsed, marker = _flash(tmp_path, "PORT=/dev/does-not-exist")
    _check_one_line_refusal(proc, elapsed, marker, tmp_path, "/dev/does-not-exist")


def test_flash_without_port_fails_at_once_in_one_line(tmp_path):
    proc, elapsed, marker = _flash(tmp_path)
    _check_one_line_refusal(proc, elapsed, marker, tmp_path, "no PORT given")


def test_dry_run_shows_avrdude_for_the_mega2560_under_timeout(tmp_path):
    env, marker = _fake_avrdude(tmp_path)
    proc = subprocess.run(["make", "-n", "-C", str(HIL), "flash", "PORT=/dev/null",
                           f"BUILD={tmp_path / 'build'}"],
                          capture_output=True, text=True, timeout=60, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = proc.stdout
    lines = [ln for ln in out.splitlines() if "flash:w:" in ln]
    assert len(lines) == 1, out[-3000:]
    cmd = lines[0]
    for part in ("timeout", "avrdude", "-p atmega2560", "-c wiring", "-P '/dev/null'", "-b 115200", "-D",
                 f"-U flash:w:{tmp_path / 'build' / 'firmware' / 'ankle_rig.hex'}:i"):
        assert part in cmd, (part, cmd)
    assert cmd.index("timeout") < cmd.index("avrdude")
    # the public stage keeps its shape: deps (dpkg -s) before the sub-make that builds, build before flash
    assert "dpkg -s" in out and out.index("dpkg -s") < out.index("flash:w:")
    assert out.index("ankle_rig.elf") < out.index("flash:w:")
    assert not marker.exists()
    assert not (tmp_path / "build").exists()                # a dry run writes nothing
