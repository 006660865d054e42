"""``ankle-ocp rom``: the passive ROM as the rig measures it, on the twin whose foot resists past a
ROM we chose (and on the real firmware under the emulator, one direction): within a degree of
the true end of the range, the foot unloaded and back at neutral after each direction; the file
becomes the protocol's ROM only once a clinician accepted it."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ankle_ocp.formats.rom_assessment import read_assessment
from ankle_ocp.model import PatientModel, rig_axes
from ankle_ocp.rom import Rom
from hil.emulator_rig import EmulatorRig
from hil.rom_assess import assess_rom, direction_path
from hil.sim_rig import SimRig
from ankle_ocp.limits import RigLimits
from tests.conftest import run_cli
from tests.helpers import track_truth

AXES = (10.0, 79.0, 42.0, 22.0)


def _rig(foot: Rom, side: str = "right", axes=AXES) -> SimRig:
    rig = SimRig(sim_axes=axes, realtime=False, foot_rom=foot, side=side)
    rig.connect()
    with rig.homing():
        rig.zero()
    return rig


@pytest.mark.parametrize("axes, side, foot", [
    (AXES, "right", Rom(20.0, 30.0, 30.0, 15.0)),
    ((12.0, 75.0, 38.0, 26.0), "left", Rom(12.0, 25.0, 22.0, 10.0)),
])
def test_the_measured_rom_is_within_a_degree_of_the_feet_and_each_direction_ends_unloaded_at_neutral(axes, side, foot):
    model = PatientModel(*axes, side=side)
    rig = _rig(foot, side, axes)
    seen = track_truth(rig, 0.01)
    res = assess_rom(rig, model, cap=Rom(35, 35, 40, 25), echo=None)
    rom = res.rom()
    err = {k: rom[k] - getattr(foot, k) for k in rom}
    print(f"\n[rom] {side} foot {foot.text()}: measured " + ", ".join(f"{k.upper()} {v:.2f}" for k, v in rom.items())
          + " deg; error " + ", ".join(f"{k.upper()} {v:+.2f}" for k, v in err.items()))
    assert all(d.stopped_by == "resistance" for d in res.directions), res.lines()
    assert all(-0.5 < e < 1.0 for e in err.values()), err
    moment = max(max(abs(t["m_alpha"]), abs(t["m_beta"])) for t in seen)
    assert moment < 2.0 and rig.firmware.overloads == 0      # the host stopped first, gently
    end = seen[-1]
    assert abs(end["alpha"]) < 0.5 and abs(end["beta"]) < 0.5 and end["m_alpha"] == end["m_beta"] == 0.0


def test_no_resistance_up_to_the_cap_and_the_rig_range_are_said_so():
    model = PatientModel(*AXES)
    rig = _rig(Rom(60.0, 80.0, 60.0, 40.0))                  # a foot far more supple than the caps
    res = assess_rom(rig, model, cap=Rom(10, 60, 12, 8), directions=("DF", "PF", "EV"), echo=None)
    by = {d.name: d for d in res.directions}
    assert by["DF"].onset_deg is None and by["DF"].stopped_by == "cap" and abs(by["DF"].reached_deg - 10) < 0.6
    x, _ = direction_path(model, "PF", 60.0, RigLimits())
    assert x[-1] < 60.0 and by["PF"].stopped_by == "the rig range" and by["PF"].cap_deg == pytest.approx(x[-1])
    assert by["EV"].onset_deg is None


def test_rom_on_the_real_firmware_finds_the_eversion_end(emulator_built):
    """One direction on the emulator (real time): the firmware's ADC current, the same end-feel."""
    foot = Rom(20.0, 30.0, 30.0, 12.0)
    rig = EmulatorRig(sim_axes=AXES, foot_rom=foot)
    rig.connect()
    with rig.homing():
        rig.zero()
    res = assess_rom(rig, PatientModel(*AXES), directions=("EV",), cap=Rom(20, 20, 20, 20), echo=None)
    ev = res.directions[0]
    print(f"\n[rom] emulator: EV {ev.onset_deg} deg for a foot EV {foot.ev:g} ({ev.stopped_by})")
    assert ev.stopped_by == "resistance" and -0.5 < ev.onset_deg - foot.ev < 1.0


def test_cli_rom_then_accept_then_plan_from_it(tmp_path, capsys, fast_rig):
    model = PatientModel(*AXES, ttj_ci95_deg=0.4, stj_ci95_deg=1.5)
    model.save(tmp_path / "model.json")
    rc, out, err = run_cli(["rom", tmp_path, "--rig", "sim", "--sim-rom", "20,30,30,15", "--cap", "30,35,35,25"], capsys)
    assert rc == 0, err
    f = tmp_path / "rom_assessment.json"
    doc = read_assessment(f)
    assert doc["accepted"] is None and all(abs(doc["rom_deg"][k] - v) < 1.0 for k, v in
                                           (("df", 20), ("pf", 30), ("inv", 30), ("ev", 15)))
    # not accepted: plan refuses it, exit 2, one line
    rc, _, err = run_cli(["plan", tmp_path / "model.json", "--rom-from", f, "--out", tmp_path / "plan.csv", "--quiet"],
                         capsys)
    assert rc == 2 and "not accepted" in err and len(err.strip().splitlines()) == 1
    rc, out, err = run_cli(["rom", "--accept", f, "--by", "Dr. A", "--confirm"], capsys)
    assert rc == 0 and "accepted by Dr. A" in out
    rc, _, err = run_cli(["rom", "--accept", f, "--by", "Dr. B", "--confirm"], capsys)
    assert rc == 2 and "already accepted by Dr. A" in err
    # the default protocol's exercises go to DF 15 / PF 20, INV 20 / EV 10: inside the measured ROM
    rc, _, err = run_cli(["plan", tmp_path / "model.json", "--rom-from", f, "--out", tmp_path / "plan.csv", "--quiet"],
                         capsys)
    assert rc == 0, err
    summary = json.loads((tmp_path / "plan.summary.json").read_text())
    assert summary["rom_from"] == str(f) and summary["rom_deg"]["ev"] == read_assessment(f)["accepted"]["rom_deg"]["ev"]


@pytest.mark.parametrize("args, word", [
    (["--cap", "30,35,35"], "--cap"),
    (["--cap", "30,35,35,0"], "--cap"),
    (["--directions", "DF,UP"], "--directions"),
    (["--directions", "DF,DF"], "--directions"),
    (["--current-limit-a", "2"], "ceiling"),
    (["--current-limit-a", "-0.1"], "positive"),
])
def test_cli_rom_bad_input_is_one_line_exit_2_and_nothing_moves(tmp_path, capsys, fast_rig, args, word):
    PatientModel(*AXES).save(tmp_path / "model.json")
    rc, _, err = run_cli(["rom", tmp_path, "--rig", "sim", *args], capsys)
    assert rc == 2 and word in err and not fast_rig[0], err
    assert not (tmp_path / "rom_assessment.json").exists()


def test_an_edited_or_foreign_assessment_is_refused_by_plan(tmp_path, capsys):
    PatientModel(*AXES).save(tmp_path / "model.json")
    for text, word in (('{"format": "something else"}', "not a rom assessment"),
                       ("not json", "not JSON"),
                       (json.dumps({"format": "ankle-ocp rom assessment", "version": 1,
                                    "rom_deg": {"df": 200, "pf": 1, "inv": 1, "ev": 1}, "accepted": None}), "rom_deg.df")):
        (tmp_path / "r.json").write_text(text)
        rc, _, err = run_cli(["plan", tmp_path / "model.json", "--rom-from", tmp_path / "r.json", "--out",
                              tmp_path / "p.csv", "--quiet"], capsys)
        assert rc == 2 and word in err and len(err.strip().splitlines()) == 1, err
