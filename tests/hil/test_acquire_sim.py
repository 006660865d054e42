"""ankle-ocp acquire on the in-process twin (simulated time): identification recovers the hidden
axes, samples survive faults and Ctrl-C, bad input is refused before anything moves."""
from __future__ import annotations

import numpy as np
import pytest

from ankle_ocp.model import PatientModel, axis_angle_between_deg
from hil.acquire import acquire
from hil.executor import RunAborted
from ankle_ocp.formats.pattern import parse_pattern
from hil.sim_rig import SimRig
from ankle_ocp.formats.session import read_session
from tests.conftest import run_cli

HIDDEN = (12.0, 75.0, 38.0, 26.0)


def test_acquire_then_identify_recovers_hidden_axes(tmp_path, capsys, fast_rig):
    from ankle_ocp.encoders import EncoderModel
    from identification.fit import identify

    out = tmp_path / "session.csv"
    rc, stdout, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--sim-axes", ",".join(map(str, HIDDEN)),
                               "--pattern", "grid:20:6", "--out", out], capsys)
    assert rc == 0, err
    assert "recorded 36 of 36 samples" in stdout
    text = out.read_text()
    assert text.startswith("# rig_id: sim\n")
    s = read_session(out)
    assert s.n == 36 and np.all(np.diff(s.t_s) > 0)
    # settled samples sit on the pattern (within one count) and on the encoder grid
    pat = parse_pattern("grid:20:6")
    assert np.abs(s.psi_deg - pat[:, 0]).max() <= 0.25 and np.abs(s.theta_deg - pat[:, 1]).max() <= 0.25
    assert np.allclose(s.psi_deg / 0.25, np.round(s.psi_deg / 0.25))
    res = identify(s, EncoderModel.paper())
    m = res.model
    got = np.array([m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg])
    assert np.abs(got - HIDDEN).max() < 1.0, got
    truth = PatientModel(*HIDDEN)
    assert axis_angle_between_deg(m.ttj_axis(), truth.ttj_axis()) < 1.0
    assert axis_angle_between_deg(m.stj_axis(), truth.stj_axis()) < 1.0
    # and through the identify CLI: the rig id goes into the model
    rc, _, err = run_cli(["identify", out, "--out", tmp_path / "m.json"], capsys)
    assert rc == 0, err
    assert PatientModel.load(tmp_path / "m.json").extra["rig_id"] == "sim"
    rig = fast_rig[0][0]
    assert not rig.enabled and abs(rig.truth()["psi"]) < 0.3     # back at neutral, motors off


def test_fault_mid_acquisition_keeps_recorded_samples(tmp_path):
    rig = SimRig(sim_axes=HIDDEN, realtime=False)
    rig.at(6.0, lambda r: r.set_button(True))
    out = tmp_path / "s.csv"
    with pytest.raises(RunAborted) as ei:
        acquire(rig, parse_pattern("paper"), out, echo=None)
    assert "stop_button" in str(ei.value) and str(out) in str(ei.value)
    s = read_session(out)                                   # a valid, partial session
    assert 1 <= s.n < 16
    assert any(c.startswith("stopped after") for c in s.comments)


def test_ctrl_c_mid_acquisition_exit_130_samples_kept(tmp_path, capsys, fast_rig):
    made, events = fast_rig
    events.append((5.0, lambda r: r.interrupt()))
    out = tmp_path / "s.csv"
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--out", out], capsys)
    assert rc == 130 and "interrupted" in err
    s = read_session(out)
    assert 1 <= s.n < 16
    assert not made[0].enabled


def test_acquire_bad_inputs_exit_2(tmp_path, capsys, fast_rig):
    out = tmp_path / "s.csv"
    pat = tmp_path / "pat.csv"
    pat.write_text("psi_deg,theta_deg\n0,0\n34,0\n")
    cases = [
        (["acquire", "--no-envelope", "--rig", "sim", "--pattern", "grid:abc", "--out", out], "--pattern"),
        (["acquire", "--no-envelope", "--rig", "sim", "--pattern", tmp_path / "none.csv", "--out", out], "none.csv"),
        (["acquire", "--no-envelope", "--rig", "sim", "--sim-axes", "1,2", "--out", out], "--sim-axes"),
        (["acquire", "--no-envelope", "--rig", "sim", "--pattern", pat, "--out", out, "--rig-config", tmp_path / "r.toml"], "outside the rig range"),
    ]
    (tmp_path / "r.toml").write_text("[gimbal]\nrange_deg = [[-30, 30], [-30, 30]]\n")
    for args, word in cases:
        rc, _, err = run_cli(args, capsys)
        assert rc == 2, (args, err)
        assert word in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists() and not fast_rig[0]              # nothing was opened or written
    out.write_text("# precious\npsi_deg,theta_deg,phi_deg\n1,2,3\n")
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--out", out], capsys)
    assert rc == 2 and "--force" in err and "precious" in out.read_text()


def test_the_twins_patient_is_the_foot_given_by_side(tmp_path, capsys, fast_rig):
    """``acquire --side left --sim-axes A``: the twin holds a left foot with the anatomical axes A
    (mirrored into the rig), the patient ``ankle-ocp session --side left`` and the demo mean. A right
    foot was simulated before, and the left-foot fit found the mirror image of A."""
    out, model = tmp_path / "s.csv", tmp_path / "m.json"
    axes = (14.0, 72.0, 35.0, 28.0)
    rc, _, err = run_cli(["acquire", "--rig", "sim", "--sim-axes", "14,72,35,28", "--side", "left",
                          "--pattern", "grid:5:3", "--out", out], capsys)
    assert rc == 0, err
    rc, _, err = run_cli(["identify", out, "--side", "left", "--out", model], capsys)
    assert rc == 0, err
    m, truth = PatientModel.load(model), PatientModel(*axes, side="left")
    assert axis_angle_between_deg(m.ttj_axis(), truth.ttj_axis()) < max(1.0, m.ttj_ci95_deg)
    assert axis_angle_between_deg(m.stj_axis(), truth.stj_axis()) < max(1.0, m.stj_ci95_deg)
    assert abs(m.phi_y_deg - axes[3]) < 10.0 and abs(m.theta_z_deg - axes[0]) < 3.0   # not the mirror image
