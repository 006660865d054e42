"""The bring-up check of the current sensing (WIRING.md section 8): at rest, free, and with a known
weight on the theta gimbal, on the twin and on the real firmware under simavr; a sense that reads
half the current, or a broken one, is found."""
from __future__ import annotations

import pytest

from hil.bringup import current_check
from hil.emulator_rig import EmulatorRig
from hil.sim_rig import SimRig
from tests.helpers import arm  # noqa: F401  (the same start as the other rig tests)

WEIGHT_NM = -1.96          #: 2 kg, 10 cm in front of the theta axis: pulls theta down


def _sim(**hooks) -> SimRig:
    rig = SimRig(realtime=False)
    rig.connect()
    with rig.homing():
        rig.zero()
    for name, args in hooks.items():
        getattr(rig, name)(*args)
    return rig


def test_the_bring_up_check_reads_the_known_weight_and_finds_a_bad_sense():
    free = current_check(_sim(), "theta")
    assert free.ok and all(0.1 < c < 0.4 for c in free.free_a), free.lines()
    loaded = current_check(_sim(load=("theta", WEIGHT_NM)), "theta", WEIGHT_NM)
    print("\n[bring-up] twin: " + "; ".join(loaded.lines()))
    assert loaded.ok and abs(loaded.read_load_nm - abs(WEIGHT_NM)) < 0.15 * abs(WEIGHT_NM)
    half = current_check(_sim(load=("theta", WEIGHT_NM), sense=("theta", "ok", 0.5)), "theta", WEIGHT_NM)
    assert not half.ok and "sense's gain" in half.problems[0]
    broken = current_check(_sim(sense=("theta", "short")), "theta")
    assert not broken.ok and any("ENABLE refused" in p for p in broken.problems), broken.lines()


def test_the_bring_up_check_on_the_real_firmware(emulator_built):
    rig = EmulatorRig()
    rig.connect()
    try:
        with rig.homing():
            rig.zero()
        rig.load("theta", WEIGHT_NM)
        res = current_check(rig, "theta", WEIGHT_NM)
    finally:
        rig.close()
    print("\n[bring-up] emulator: " + "; ".join(res.lines()))
    assert res.ok and abs(res.read_load_nm - abs(WEIGHT_NM)) < 0.15 * abs(WEIGHT_NM)
