"""The firmware build works when the Arduino core appears during the same make run.

On a fresh machine `make test` installs the Debian packages (``deps``) and builds the firmware in one
make run. A fake install step stands in for apt-get here: the core is copied into a folder that does
not exist when make reads ``hil/Makefile``, so a source list resolved at parse time would be empty
and the link would fail (``undefined reference to 'main'``).
"""
from __future__ import annotations

import subprocess
from pathlib import Path

HIL = Path(__file__).resolve().parents[1] / "hil"
SYSTEM_ARDUINO = Path("/usr/share/arduino")


def test_firmware_builds_when_the_core_appears_during_the_run(tmp_path):
    arduino = tmp_path / "arduino"          # absent when make parses the Makefile
    fake = tmp_path / "fake_install.mk"
    fake.write_text(
        "deps: fake-install\n"
        "fake-install:\n"
        f"\tmkdir -p {arduino}/hardware/arduino\n"
        f"\tcp -r {SYSTEM_ARDUINO}/hardware/arduino/avr {arduino}/hardware/arduino/\n"
    )
    assert not arduino.exists()
    proc = subprocess.run(
        ["make", "-C", str(HIL), "-f", "Makefile", "-f", str(fake), "firmware",
         f"BUILD={tmp_path / 'build'}", f"ARDUINO_DIR={arduino}"],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    fw = tmp_path / "build" / "firmware"
    core_objects = list((fw / "core").glob("*.o"))
    assert len(core_objects) >= 10                       # the core was compiled, not archived empty
    assert (fw / "ankle_rig.hex").stat().st_size > 10_000
    assert str(arduino) in proc.stdout                  # compiled against the freshly installed core


def test_core_source_list_is_read_after_deps():
    """A dry run shows the order: ``deps`` first, then a sub-make that reads the Makefile anew."""
    proc = subprocess.run(["make", "-n", "-C", str(HIL), "firmware"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "dpkg -s" in out and "STAGE=build" in out
    assert out.index("dpkg -s") < out.index("STAGE=build")
