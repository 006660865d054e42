"""identify accepts a therapy run log: its measured ψ, θ, φ are a continuous session, so every run
can refine the model (Tsoi et al. 2011 refine a biaxial ankle model online during rehabilitation)."""
import json

from ankle_ocp.formats.pattern import parse_pattern
from ankle_ocp.model import PatientModel, axis_angle_between_deg
from hil.acquire import acquire
from hil.sim_rig import SimRig
from tests.conftest import run_cli
from tests.helpers import schema_errors

TRUTH = (12.0, 75.0, 38.0, 26.0)
PROTOCOL = ('rest_s = 0.1\n[rom_deg]\ndf = 20\npf = 40\ninv = 30\nev = 15\n'
            '[[exercise]]\nkind = "circumduction"\ndf_deg = 12\npf_deg = 15\ninv_deg = 12\nev_deg = 10\n'
            'reps = 1\nmax_speed_dps = 45\n')


def test_identify_from_a_run_log_recovers_the_axes(tmp_path, capsys, fast_rig):
    d = tmp_path / "s"
    # the model the therapy was planned with, 4.4 / 5.0 deg off the truth: its cones say so (a model off
    # by more than its cones is stopped by the run's model check, docs/safety.md H31)
    start = PatientModel(10.0, 79.0, 42.0, 22.0, ttj_ci95_deg=5.0, stj_ci95_deg=6.0)
    start.save(d / "model.json")
    (d / "protocol.toml").write_text(PROTOCOL)
    rc, _, err = run_cli(["plan", d, "--quiet"], capsys)
    assert rc == 0, err
    rc, _, err = run_cli(["run", d, "--rig", "sim", "--sim-axes", ",".join(map(str, TRUTH))], capsys)
    assert rc == 0, err
    rc, out, err = run_cli(["identify", d / "run_log.csv", "--out", tmp_path / "refined.json"], capsys)
    assert rc == 0, err
    assert "continuous" in out
    refined = PatientModel.load(tmp_path / "refined.json")
    truth = PatientModel(*TRUTH)
    for got, want, was in ((refined.ttj_axis(), truth.ttj_axis(), start.ttj_axis()),
                           (refined.stj_axis(), truth.stj_axis(), start.stj_axis())):
        assert axis_angle_between_deg(got, want) < 0.5 * axis_angle_between_deg(was, want)
    d2 = json.loads((tmp_path / "refined.json").read_text())
    assert d2["fit"]["n_samples"] > 100


def test_a_run_log_with_faults_only_is_refused(tmp_path, capsys):
    log = tmp_path / "run.csv"
    log.write_text("t_s,psi_cmd_deg,theta_cmd_deg,psi_deg,theta_deg,phi_deg,fault\n"
                   + "".join(f"{k * 0.01:.2f},0,0,0,0,0,4\n" for k in range(10)))
    rc, _, err = run_cli(["identify", log, "--out", tmp_path / "m.json"], capsys)
    assert rc == 2 and "0 rows without a fault" in err and len(err.strip().splitlines()) == 1


def test_a_run_log_is_identified_with_the_sessions_and_its_refinement_judged(tmp_path, capsys, fast_rig):
    d = tmp_path / "s"
    acquire(SimRig(sim_axes=TRUTH, realtime=False), parse_pattern("grid:12:4"), d / "session.csv", echo=None)
    rc, _, err = run_cli(["identify", d], capsys)
    assert rc == 0, err
    (d / "protocol.toml").write_text(PROTOCOL)
    assert run_cli(["plan", d, "--quiet"], capsys)[0] == 0
    rc, _, err = run_cli(["run", d, "--rig", "sim", "--sim-axes", ",".join(map(str, TRUTH))], capsys)
    assert rc == 0, err
    rc, out, err = run_cli(["identify", d / "session.csv", d / "run_log.csv", "--out", tmp_path / "refined.json"], capsys)
    assert rc == 0, err
    doc = json.loads((tmp_path / "refined.json").read_text())
    assert [a["mode"] for a in doc["fit"]["acquisitions"]] == ["stop-and-go", "continuous"]
    assert doc["refinement"]["verdict"] == "accepted" and "ACCEPTED" in out
    assert schema_errors(doc) == []
    # the model it refines given by hand, with an STJ axis far from these data: flagged, not silently accepted
    wrong = PatientModel.load(d / "model.json")
    wrong = PatientModel(wrong.theta_z_deg, wrong.theta_y_deg, wrong.phi_z_deg + 6.0, wrong.phi_y_deg,
                         ttj_ci95_deg=0.3, stj_ci95_deg=0.5)
    wrong.save(tmp_path / "wrong.json")
    rc, out, err = run_cli(["identify", d / "session.csv", d / "run_log.csv", "--previous", tmp_path / "wrong.json",
                            "--out", tmp_path / "flagged.json"], capsys)
    assert rc == 0, err
    assert "disagree" in err and json.loads((tmp_path / "flagged.json").read_text())["refinement"]["disagrees"] is True
    rc, _, err = run_cli(["identify", d / "session.csv", d / "run_log.csv", "--loss", "huber", "--out",
                          tmp_path / "x.json"], capsys)
    assert rc == 2 and "--loss" in err and len(err.strip().splitlines()) == 1


def test_a_refit_is_judged_by_how_its_data_relate_to_the_previous_models(tmp_path, capsys, fast_rig):
    """Each model lists the sha256 of what it was fitted to: a refit of the sessions and a run against
    the sessions' model is nested, a second run's refit against the first run's (the sessions again,
    another run) shares data, and the run alone against the sessions' model is independent; each
    change is judged against both cones combined."""
    d = tmp_path / "s"
    acquire(SimRig(sim_axes=TRUTH, realtime=False), parse_pattern("grid:12:4"), d / "session.csv", echo=None)
    assert run_cli(["identify", d], capsys)[0] == 0
    (d / "protocol.toml").write_text(PROTOCOL)
    assert run_cli(["plan", d, "--quiet"], capsys)[0] == 0
    for k in (1, 2):
        rc, _, err = run_cli(["run", d, "--rig", "sim", "--sim-axes", ",".join(map(str, TRUTH)), "--sim-seed", k,
                              "--log", tmp_path / f"run{k}.csv"], capsys)       # another twin: other data
        assert rc == 0, err
    session_model = json.loads((d / "model.json").read_text())
    assert [x["source"] for x in session_model["data"]] == [str(d / "session.csv")]

    def refit(out, *inputs, previous):
        rc, _, err = run_cli(["identify", *inputs, "--previous", previous, "--out", tmp_path / out], capsys)
        assert rc == 0, err
        return json.loads((tmp_path / out).read_text())["refinement"]

    first = refit("first.json", d / "session.csv", tmp_path / "run1.csv", previous=d / "model.json")
    second = refit("second.json", d / "session.csv", tmp_path / "run2.csv", previous=tmp_path / "first.json")
    alone = refit("alone.json", tmp_path / "run2.csv", previous=d / "model.json")
    assert (first["data"], second["data"], alone["data"]) == ("nested", "shared", "independent")
    assert first["nested"] and not second["nested"]
    for r in (first, second):                    # the same foot: no flag
        assert not r["disagrees"] and r["axes"]["ttj"]["moved_deg"] > 0, r
    for r in (first, second, alone):             # the cone of the change: wider than either cone alone
        assert all(a["allowed_deg"] > max(a["previous_cone_deg"], a["cone_deg"]) for a in r["axes"].values()), r
