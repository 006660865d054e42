"""Issue 4 evidence (g): ``ankle-ocp acquire`` on the emulator (real firmware under simavr, hidden
patient axes), then ``identify``, recovers the hidden axes within 1 deg. Real time (~45 s)."""
from __future__ import annotations

import time


import numpy as np

from ankle_ocp.model import PatientModel, axis_angle_between_deg
from ankle_ocp.formats.session import read_session
from tests.conftest import run_cli

HIDDEN = (12.0, 75.0, 38.0, 26.0)
#: every pose and pre-pose of it within this patient's reach: grid:20:6 puts (20, 20) at the edge of
#: it (conditioning < 0.05), where the emulator's plant, which has no rigid stop (docs/safety.md
#: H14), can leave the chain's branch and read the platform 60 deg off
PATTERN = "grid:18:6"




def test_g_acquire_on_emulator_then_identify_recovers_hidden_axes(emulator_built, tmp_path, capsys):
    out = tmp_path / "session.csv"
    t0 = time.monotonic()
    rc, stdout, err = run_cli(["acquire", "--no-envelope", "--rig", "emulator", "--home", "--confirm", "--sim-axes", ",".join(map(str, HIDDEN)),
                               "--pattern", PATTERN, "--out", out], capsys)
    took = time.monotonic() - t0
    assert rc == 0, err
    assert "recorded 36 of 36 samples" in stdout
    assert out.read_text().startswith("# rig_id: emulator\n")
    s = read_session(out)
    assert s.n == 36
    rc, stdout2, err = run_cli(["identify", out, "--out", tmp_path / "model.json"], capsys)
    assert rc == 0, err
    m = PatientModel.load(tmp_path / "model.json")
    got = np.array([m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg])
    truth = PatientModel(*HIDDEN)
    print(f"acquire {took:.1f} s; identified {got.round(3)} vs hidden {HIDDEN}; "
          f"TTJ off {axis_angle_between_deg(m.ttj_axis(), truth.ttj_axis()):.3f} deg, "
          f"STJ off {axis_angle_between_deg(m.stj_axis(), truth.stj_axis()):.3f} deg")
    assert np.abs(got - HIDDEN).max() < 1.0, got
    assert m.extra.get("rig_id") == "emulator"
