"""ankle-ocp study and identify --batch on the Dask engine: a tiny study, resume, bad TOML, a bad session."""
import csv
import io

import pytest

from ankle_ocp.app.study.run import run_study
from ankle_ocp.app.study.spec import parse_study
from ankle_ocp.app.study.tasks import draw_patient
from tests.conftest import run_cli

#: two cheap arms (3×3 grids of ±10° and ±15°, acquired on the twin's simulated clock): a few seconds per task
TINY = {"study": {"patients": 2, "seed": 7, "reference": "narrow"},
        "patients": {"prior": "anatomical", "left_fraction": 0.5},
        "arm": [{"name": "narrow", "pattern": "grid:10:3"}, {"name": "wide", "pattern": "grid:15:3"}]}


def _table(path):
    return list(csv.DictReader(io.StringIO(path.read_text())))


def test_tiny_study_rows_summary_and_resume(tmp_path):
    study = parse_study(TINY, "tiny.toml")
    res = run_study(study, tmp_path / "out", workers=1, processes=False, progress=False)
    rows = _table(res["table"])
    assert [(r["patient"], r["arm"]) for r in rows] == [("0", "narrow"), ("0", "wide"), ("1", "narrow"), ("1", "wide")]
    for r in rows:
        assert r["error"] == ""
        truth = draw_patient(study, int(r["patient"]))
        assert r["side"] == truth.side and r["seed"] == "7"
        # a real identification: errors of a fraction of a degree, consistent with the reported cones
        for k in ("ttj", "stj"):
            assert 0 < float(r[f"{k}_err_deg"]) < 3 * float(r[f"{k}_sd_deg"]) + 0.05
            assert float(r[f"{k}_ci95_deg"]) > float(r[f"{k}_sd_deg"])
    assert {r["side"] for r in rows} <= {"left", "right"}
    # the wider grid excites the axes more: smaller reported sd for every patient
    for p in ("0", "1"):
        sd = {r["arm"]: float(r["ttj_sd_deg"]) for r in rows if r["patient"] == p}
        assert sd["wide"] < sd["narrow"]
    html = res["summary"].read_text()
    assert "Improvement over narrow" in html and "data:image/png;base64" in html

    # resume: a lost row is recomputed, the others are read back; the table is byte-identical
    first = res["table"].read_bytes()
    lost = sorted((tmp_path / "out" / "rows").glob("*-p000001-narrow-*.json"))
    assert len(lost) == 1
    kept = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "out" / "rows").glob("*.json") if p != lost[0]}
    lost[0].unlink()
    res2 = run_study(study, tmp_path / "out", workers=1, processes=False, progress=False)
    assert res2["table"].read_bytes() == first
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "out" / "rows").glob("*.json")
            if p.name in kept} == kept
    assert lost[0].exists()


@pytest.mark.parametrize("text,expect", [
    ("[study]\npatients = 0\n[[arm]]\npattern = 'paper'\n", "study.patients: expected a value from 1"),
    ("[study]\npatients = 2\n", "arm: the study has no acquisition arms"),
    ("[[arm]]\npattern = 'spiral'\n", "arm[1].pattern: expected one of paper"),
    ("[[arm]]\npattern = 'grid:20:x'\n", "arm[1].pattern: expected grid:AMP_DEG:N"),
    ("[patients]\nrom_deg = [20, 40]\n[[arm]]\npattern = 'paper'\n", "patients.rom_deg: expected a list of 4"),
    ("[patients]\nprior = 'gaussian'\n[[arm]]\npattern = 'paper'\n", "patients.prior: expected one of anatomical"),
    ("[[arm]]\npattern = 'paper'\n[[arm]]\npattern = 'paper'\n", "two arms are named 'paper'"),
    ("[study]\nreference = 'x'\n[[arm]]\npattern = 'paper'\n", "study.reference: no arm is named 'x'"),
    ("[rig]\nbacklash = 1\n[[arm]]\npattern = 'paper'\n", "rig.backlash: unknown key"),
    ("[protocol]\nfile = 'nope.toml'\n[[arm]]\npattern = 'paper'\n", "nope.toml: no such file"),
    ("[study\n", "not valid TOML"),
])
def test_bad_study_toml_is_one_line_exit_2(tmp_path, capsys, text, expect):
    p = tmp_path / "s.toml"
    p.write_text(text)
    rc, out, err = run_cli(["study", p, "--out", tmp_path / "o"], capsys)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert expect in lines[0] and (str(p) in lines[0] or "nope.toml" in expect), lines[0]
    assert not (tmp_path / "o").exists()


def test_identify_batch_reports_a_bad_session_and_identifies_the_rest(tmp_path, capsys):
    cohort = tmp_path / "cohort"
    cohort.mkdir()
    for i, axes in enumerate(("10,79,42,22", "14,72,35,28")):
        rc, _, err = run_cli(["simulate", "--axes", axes, "--pattern", "grid:12:4", "--seed", i,
                              "--out", cohort / f"p{i}.csv"], capsys)
        assert rc == 0, err
    (cohort / "bad.csv").write_text("psi_deg,theta_deg,phi_deg\n1,2,abc\n")
    rc, out, err = run_cli(["identify", "--batch", cohort, "--out", tmp_path / "ids", "--workers", "1"], capsys)
    assert rc == 3, err
    rows = {r["session"].rsplit("/", 1)[-1]: r for r in _table(tmp_path / "ids" / "identify.csv")}
    assert set(rows) == {"bad.csv", "p0.csv", "p1.csv"}
    assert rows["bad.csv"]["status"] == "BadInput" and rows["bad.csv"]["exit_code"] == "2"
    assert "line 2, column phi_deg" in rows["bad.csv"]["error"]
    for name, (tz, pz) in (("p0.csv", (10, 42)), ("p1.csv", (14, 35))):
        r = rows[name]
        assert r["status"] == "ok" and (tmp_path / "ids" / "models" / f"{name[:-4]}.model.json").exists()
        assert abs(float(r["theta_z_deg"]) - tz) < 1.5 and abs(float(r["phi_z_deg"]) - pz) < 1.5
    assert "2 of 3 sessions identified" in out
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "bad.csv: line 2" in lines[0] and "Traceback" not in err, err


def test_a_worker_killed_mid_study_costs_only_its_task(tmp_path):
    """SIGKILL one of two worker processes while it runs a task: the study still ends with every row
    exactly once, none failed (byte-identity with a fresh run: benchmarks/study.py)."""
    import os
    import signal
    import threading
    import time

    from ankle_ocp.app.study import engine

    # one 3×3 grid (4 poses leave the axes undetermined: identify refuses them)
    study = parse_study({**TINY, "study": {"patients": 2, "seed": 7}, "arm": [TINY["arm"][0]]},
                        "kill.toml")
    client = engine.open_client(2)
    pids = client.run(os.getpid)
    killed = []

    def kill_a_busy_worker():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            busy = [w for w, tasks in client.processing().items() if tasks]
            if busy:
                time.sleep(0.5)                       # well inside the task (several seconds)
                os.kill(pids[busy[0]], signal.SIGKILL)
                killed.append(busy[0])
            time.sleep(0.05)

    th = threading.Thread(target=kill_a_busy_worker, daemon=True)
    th.start()
    try:
        res = run_study(study, tmp_path / "killed", client=client, progress=False)
    finally:
        th.join(timeout=5)
        engine.close_client(client)
    assert killed
    files = sorted(p.name for p in (tmp_path / "killed" / "rows").glob("*.json"))
    assert len(files) == 2 and all(not r["error"] for r in res["rows"])
    assert [r["patient"] for r in _table(res["table"])] == ["0", "1"]
    for r in res["rows"]:
        assert r["ttj_err_deg"] < 3 * r["ttj_sd_deg"] + 0.05 and r["stj_err_deg"] < 3 * r["stj_sd_deg"] + 0.05


def test_therapy_planned_from_the_estimate_and_run_on_the_true_ankle(tmp_path):
    from ankle_ocp.app.study.spec import load_study
    from ankle_ocp.app.study.tasks import run_task

    (tmp_path / "short.toml").write_text("rest_s = 1\n[rom_deg]\ndf = 20\npf = 40\ninv = 30\nev = 15\n[[exercise]]\n"
                                         "kind = 'dfpf'\ndf_deg = 10\npf_deg = 20\nreps = 1\nmax_speed_dps = 20\n")
    (tmp_path / "s.toml").write_text("[patients]\nprior = 'fixed'\n[[arm]]\npattern = 'grid:12:3'\n"
                                     "[protocol]\nfile = 'short.toml'\n")
    row = run_task(load_study(tmp_path / "s.toml"), 0, "grid:12:3")["row"]
    assert row["error"] == ""
    assert 3 < row["plan_s"] < 20 and row["run_completed"] and "run_stop" not in row
    assert row["plan_rom_excess_deg"] < 0.5                 # a 1 deg-accurate model keeps the true ankle in its ROM
    assert 0 < row["rms_tracking_deg"] <= row["peak_tracking_deg"] < 2


def test_the_session_arm_is_the_session_a_clinician_runs(tmp_path, capsys):
    """A study row's identified axes are those of ``ankle-ocp session --rig sim --sim-fast`` on the
    same twin (the patient's axes, foot, ROM, backlash and friction seed), to 1e-9: the arm is the
    session pipeline, population rule, envelopes and every later stage's rule included."""
    from ankle_ocp.app.study.tasks import run_task
    from ankle_ocp.model import PatientModel

    study = parse_study({"study": {"patients": 1, "seed": 3, "budget_s": 30},
                         "patients": {"prior": "fixed", "jitter_deg": 3.0, "left_fraction": 1.0},
                         "rig": {"backlash_deg": [0.0, 0.05]},
                         "arm": [{"name": "product", "pattern": "session", "first_s": 15}]}, "arm.toml")
    p = draw_patient(study, 0)
    assert p.side == "left" and p.rig_seed is not None and p.backlash_deg > 0
    row = run_task(study, 0, "product")["row"]
    assert row["error"] == "", row["error"]
    rc, out, err = run_cli(["session", "--rig", "sim", "--sim-fast", "--sim-axes", ",".join(map(repr, p.axes_deg)),
                            "--side", p.side, "--rom", p.rom.text(), "--duration-s", "30", "--first-s", "15",
                            "--backlash-deg", repr(p.backlash_deg), "--sim-seed", p.rig_seed, "--home", "--confirm",
                            "--state-dir", tmp_path / "state", "--out", tmp_path / "DIR"], capsys)
    assert rc == 0, err
    m = PatientModel.load(tmp_path / "DIR" / "model.json")
    got = [float(v) for v in row["identified_axes_deg"].split(";")]
    assert got == pytest.approx([m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg], abs=1e-9, rel=0)
    assert row["n_poses"] == sum(a["rows_recorded"] for a in m.extra["fit"]["acquisitions"]) > 0
    assert len(m.extra["fit"]["acquisitions"]) >= 2                     # the stages after the first one
    assert 0 < row["ttj_err_deg"] < 1.0 and row["acq_s"] <= 30.5
