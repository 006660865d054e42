"""Several acquisitions of one foot identified together (the two stages of a sequential design):
``ankle-ocp identify FIRST.csv SECOND.csv``. Each acquisition gets its own gimbal rest offsets (the
coast past the entry edge differs between runs of a rig), sessions that do not belong together are
refused with one line naming the file."""
from __future__ import annotations

import json

import numpy as np

from ankle_ocp.model import PatientModel, axis_angle_between_deg
from hil.acquire import acquire
from ankle_ocp.formats.pattern import parse_pattern
from hil.sim_rig import SimRig
from ankle_ocp.formats.session import read_session, write_session
from tests.conftest import run_cli

HIDDEN = (12.0, 75.0, 38.0, 26.0)


def _acquire(path, pattern: str, seed: int):
    rig = SimRig(sim_axes=HIDDEN, realtime=False, seed=seed)
    return acquire(rig, parse_pattern(pattern), path, echo=None)


def test_two_acquisitions_identified_together_each_with_its_own_rest_offsets(tmp_path, capsys):
    a, b = tmp_path / "first.csv", tmp_path / "second.csv"
    _acquire(a, "paper", seed=1)
    _acquire(b, "grid:14:4", seed=7)                 # another friction draw: another coast
    rc, out, err = run_cli(["identify", a, b, "--out", tmp_path / "model.json"], capsys)
    assert rc == 0, err
    assert "32 samples" in out and f"{a} + {b}" in out
    doc = json.loads((tmp_path / "model.json").read_text())
    fit, sd = doc["fit"], (doc["ttj"]["sd_deg"], doc["stj"]["sd_deg"])
    rest = fit["weights"]["rest"]
    assert rest["acquisitions"] == 2 and np.shape(rest["offset_counts"]) == (2, 2)
    assert np.shape(rest["offset_sd_counts"]) == (2, 2)
    m, truth = PatientModel.load(tmp_path / "model.json"), PatientModel(*HIDDEN)
    e = (axis_angle_between_deg(m.ttj_axis(), truth.ttj_axis()), axis_angle_between_deg(m.stj_axis(), truth.stj_axis()))
    # more data than either session alone, and the error is within a few reported sd
    assert e[0] < 4 * sd[0] + 0.05 and e[1] < 4 * sd[1] + 0.05, (e, sd)
    assert rest["offset_counts"][0] != rest["offset_counts"][1]
    # one session: the offsets stay a single (psi, theta) pair, as before
    rc, out, err = run_cli(["identify", a, "--out", tmp_path / "one.json"], capsys)
    assert rc == 0, err
    one = json.loads((tmp_path / "one.json").read_text())["fit"]["weights"]["rest"]
    assert np.shape(one["offset_counts"]) == (2,) and one["acquisitions"] == 1


def test_sessions_that_do_not_belong_together_are_refused(tmp_path, capsys):
    a = tmp_path / "first.csv"
    s = _acquire(a, "paper", seed=1)
    other_rig = tmp_path / "other_rig.csv"
    write_session(s, other_rig, ["rig_id: clinic-2" if c.startswith("rig_id:") else c for c in s.comments])
    rc, _, err = run_cli(["identify", a, other_rig, "--out", tmp_path / "m.json"], capsys)
    assert rc == 2 and "other_rig.csv" in err and "different rig" in err, err
    direct = tmp_path / "direct.csv"
    write_session(s, direct, [c for c in s.comments if not c.startswith("servo_rest:")])
    rc, _, err = run_cli(["identify", a, direct, "--out", tmp_path / "m.json"], capsys)
    assert rc == 2 and "direct.csv" in err and "servo rest model" in err, err
    cont = tmp_path / "cont.csv"
    write_session(read_session(a), cont, list(s.comments) + ["acquisition: continuous"])
    rc, _, err = run_cli(["identify", a, cont, "--out", tmp_path / "m.json"], capsys)
    assert rc == 2 and "cont.csv" in err and "continuous" in err, err
    rc, _, err = run_cli(["identify", a, a, "--out", tmp_path / "m.json"], capsys)    # typed twice
    assert rc == 2 and "given twice" in err and len(err.strip().splitlines()) == 1, err
    b = tmp_path / "second.csv"
    _acquire(b, "grid:10:2", seed=3)
    for opt in (["--loss", "huber"], ["--play"]):       # robust path: one rest-offset pair only
        rc, _, err = run_cli(["identify", a, b, *opt, "--out", tmp_path / "m.json"], capsys)
        assert rc == 2 and opt[0] in err and "a pair each" in err and "Traceback" not in err, err
    rc, _, err = run_cli(["identify", a, "--all-rows", "--out", tmp_path / "m.json"], capsys)   # stop-and-go
    assert rc == 2 and "--all-rows" in err and "continuous" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "m.json").exists()
