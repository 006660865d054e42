"""The firmware build works when the Arduino core appears during the same make run.

On a fresh machine `make test` installs the Debian packages (``deps``) and builds the firmware in one
make run. A fake install step stands in for apt-get here: the core is copied into a folder that does
not exist when make reads ``hil/Makefile``, so a source list resolved at parse time would be empty
and the link would fail (``undefined reference to 'main'``).
"""
from __future__ import annotations

import subprocess
from pathlib import Path

from hil.emulator_rig import EmulatorRig
from hil.protocol import PROTOCOL_VERSION
from tests.helpers import Heartbeat, arm

HIL = Path(__file__).resolve().parents[2] / "hil"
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


def test_the_arduino_ide_build_has_the_tested_serial_rings_and_runs(emulator_built):
    """Built as Arduino users build it (Debian's arduino-builder, the IDE's builder, with its own core
    build): the sketch keeps its own serial rings, 256 bytes in and 128 out (uart0.c, not the core's 64-byte
    HardwareSerial), and that firmware answers the handshake and follows a move on the emulator."""
    proc = subprocess.run(["make", "-C", str(HIL), "arduino-build"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    elf = HIL / "build" / "arduino-builder" / "ankle_rig.ino.elf"
    syms = subprocess.run(["avr-nm", "-S", "-C", str(elf)], capture_output=True, text=True, check=True).stdout
    sizes = {ln.split()[3].split(".")[0]: int(ln.split()[1], 16) for ln in syms.splitlines() if len(ln.split()) == 4}
    assert sizes.get("rx_buf") == 256 and sizes.get("tx_buf") == 128, sizes
    assert not any("HardwareSerial" in ln or ln.endswith(" Serial") for ln in syms.splitlines())
    rig = EmulatorRig(sim_axes=(10, 79, 42, 22), firmware=elf)
    info = rig.connect()
    try:
        assert info.protocol_version == PROTOCOL_VERSION
        arm(rig, psi=(-12.0, 12.0), theta=(-12.0, 12.0))
        with Heartbeat(rig):
            tm = rig.move_to(8.0, -6.0, speed_dps=20.0)
        assert abs(tm.psi_deg - 8.0) <= 0.5 and abs(tm.theta_deg + 6.0) <= 0.5 and not tm.fault   # move_to settles to 0.5°
    finally:
        rig.close()
