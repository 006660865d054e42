"""``ankle-ocp acquire --continuous`` (every telemetry row of a jerk-limited sweep) and ``identify``
on such a session (platform-encoder lag estimated and compensated): on the twin with a hidden 40 ms
platform lag (simulated time), on the emulator (real firmware, real time), stops keep the rows,
bad input is refused."""
from __future__ import annotations

import json

import numpy as np

from ankle_ocp.model import PatientModel, axis_angle_between_deg
from hil.continuous import acquire_continuous, fill_sweep, sweep_path
from ankle_ocp.formats.pattern import parse_pattern
from hil.sim_rig import SimRig
from ankle_ocp.formats.session import read_session
from tests.conftest import run_cli

HIDDEN = (12.0, 75.0, 38.0, 26.0)
LAG_S = 0.040


def _errors(model, truth=PatientModel(*HIDDEN)):
    return (axis_angle_between_deg(model.ttj_axis(), truth.ttj_axis()),
            axis_angle_between_deg(model.stj_axis(), truth.stj_axis()))


def test_continuous_sim_end_to_end_recovers_axes_and_lag(tmp_path, capsys, fast_rig):
    from identification.continuous import identify_continuous, telemetry_from_session

    out, model = tmp_path / "session.csv", tmp_path / "model.json"
    rc, stdout, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--sim-axes", ",".join(map(str, HIDDEN)),
                               "--sim-platform-lag-ms", 1000 * LAG_S, "--pattern", "grid:15:5", "--continuous",
                               "--duration-s", 40, "--out", out], capsys)
    assert rc == 0, err
    assert "telemetry rows" in stdout
    assert out.read_text().startswith("# rig_id: sim\n")
    s = read_session(out)
    assert "acquisition: continuous" in " ".join(s.comments)
    assert any("platform lag 40 ms" in c for c in s.comments)
    # every 100 Hz telemetry row, in device time, through a sweep that fits the budget
    assert np.allclose(np.diff(s.t_s), 0.01, atol=1e-6)
    assert 30.0 < s.t_s[-1] <= 40.0 and s.n == int(round(s.t_s[-1] / 0.01)) + 1
    assert np.ptp(s.psi_deg) > 29 and np.ptp(s.theta_deg) > 29
    rig = fast_rig[0][0]
    assert not rig.enabled and abs(rig.truth()["psi"]) < 0.3           # back at neutral, motors off

    rc, stdout, err = run_cli(["identify", out, "--out", model], capsys)
    assert rc == 0, err
    assert "platform encoder lag" in stdout
    m = PatientModel.load(model)
    acq = json.loads(model.read_text())["fit"]["acquisition"]
    assert acq["mode"] == "continuous" and acq["rows_recorded"] == s.n and s.n - 10 <= acq["rows_used"] + acq["rest_rows_excluded"] <= s.n
    assert abs(acq["lag_s"] - LAG_S) < 0.004, acq
    assert acq["lag_sd_s"] > 0 and acq["lag_evaluations"] > 10
    e_ttj, e_stj = _errors(m)
    # measured 0.13 / 0.02 deg (reported sd 0.15 / 0.08), lag 37.8 ms; Monte-Carlo in docs/notes/continuous-sweep.md
    assert e_ttj < 0.3 and e_stj < 0.2, (e_ttj, e_stj)
    assert m.extra["rig_id"] == "sim"
    # --all-rows keeps the rows where a gimbal waits in its count (the default may leave them out)
    rc, stdout, err = run_cli(["identify", out, "--all-rows", "--out", model, "--force"], capsys)
    assert rc == 0, err
    every = json.loads(model.read_text())["fit"]["acquisition"]
    assert every["rest_rows_excluded"] == 0 and every["rows_used"] >= s.n - 10
    assert max(_errors(PatientModel.load(model))) < 0.3
    # the test has teeth: without the lag compensation the same rows give 0.97 / 0.46 deg
    raw = identify_continuous(telemetry_from_session(s), lag_s=0.0)["identification"].model
    assert _errors(raw)[0] > 0.5 and _errors(raw)[1] > 0.3, _errors(raw)


def test_fault_mid_sweep_keeps_rows_exit_3(tmp_path, capsys, fast_rig):
    made, events = fast_rig
    events.append((6.0, lambda r: r.set_button(True)))
    out = tmp_path / "s.csv"
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--pattern", "paper", "--continuous", "--out", out], capsys)
    assert rc == 3 and "stop_button" in err and str(out) in err
    assert len(err.strip().splitlines()) == 1
    s = read_session(out)                                    # a valid, partial session
    stopped = [c for c in s.comments if c.startswith("stopped after")]
    assert stopped and "stop_button" in stopped[0] and f"{s.n} rows" in stopped[0]
    # every row up to the button (~6 s after construction, ~5.9 s into the sweep) is there
    assert 5.0 < s.t_s[-1] < 6.0 and s.n >= 500 and np.all(np.diff(s.t_s) > 0)
    assert not made[0].enabled


def test_ctrl_c_mid_sweep_exit_130_rows_kept(tmp_path, capsys, fast_rig):
    made, events = fast_rig
    events.append((4.0, lambda r: r.interrupt()))
    out = tmp_path / "s.csv"
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--continuous", "--out", out], capsys)
    assert rc == 130 and "interrupted" in err
    s = read_session(out)
    assert s.n >= 300 and any("interrupted" in c for c in s.comments if c.startswith("stopped after"))
    assert not made[0].enabled


def test_sweep_fills_the_budget_forward_and_back():
    pat = parse_pattern("paper")
    poses = fill_sweep(pat, None, 45.0)
    serpentine = np.vstack([pat, pat[::-1][1:], pat[1:], pat[::-1][1:]])   # the turning pose once
    assert len(poses) > len(pat) and np.allclose(poses, serpentine[:len(poses)])
    assert sweep_path(poses)[0][-1] <= 45.0 < sweep_path(serpentine[:len(poses) + 1])[0][-1]


def test_library_acquire_returns_session_and_writes_as_it_goes(tmp_path):
    rig = SimRig(sim_axes=HIDDEN, realtime=False, platform_lag_s=LAG_S)
    out = tmp_path / "s.csv"
    in_file = []

    def on_row(i, tm):
        if i == 200:                                         # earlier rows are already in the file
            in_file.append(len([ln for ln in out.read_text().splitlines() if ln and not ln.startswith("#")]) - 1)

    s = acquire_continuous(rig, parse_pattern("grid:10:2"), out, on_row=on_row, echo=None)
    assert s.n == read_session(out).n > 200 and in_file and in_file[0] >= 190


def test_second_acquisition_on_one_connection_records_only_its_own_sweep():
    """A continuous sweep after a stop-and-go acquisition on the same rig (the sequential design's
    second stage) must not take in the telemetry buffered during the first one."""
    from hil.acquire import acquire
    from hil.continuous import sweep_plan

    rig = SimRig(sim_axes=HIDDEN, realtime=False, platform_lag_s=LAG_S)
    acquire(rig, parse_pattern("paper")[:4], None, echo=None)
    assert rig.sim_time > 3.0
    pat = parse_pattern("grid:10:2")
    s = acquire_continuous(rig, pat, None, zero=False, echo=None)
    planned = sweep_plan(pat).duration
    assert s.t_s[0] == 0.0 and planned - 0.1 <= s.t_s[-1] <= planned + 0.5


def _write(path, rows, comments=("acquisition: continuous",)):
    path.write_text("".join(f"# {c}\n" for c in comments) + "psi_deg,theta_deg,phi_deg,t_s\n"
                    + "".join(",".join(f"{x:g}" for x in r) + "\n" for r in rows))
    return path


def test_identify_bad_continuous_sessions_exit_2(tmp_path, capsys):
    t = np.arange(120) * 0.01
    rows = np.column_stack([10 * np.sin(t), 10 * np.cos(t), 5 * np.sin(2 * t), t])
    short = _write(tmp_path / "short.csv", rows[:30])
    back = rows.copy()
    back[70, 3] = back[69, 3]                                # a repeated time stamp
    backwards = _write(tmp_path / "back.csv", back)
    no_t = tmp_path / "no_t.csv"
    no_t.write_text("# acquisition: continuous\npsi_deg,theta_deg,phi_deg\n"
                    + "".join(f"{a:g},{b:g},{c:g}\n" for a, b, c, _ in rows))
    ok = _write(tmp_path / "ok.csv", rows)
    cases = [([short], ["short.csv", "at least 50 rows", "found 30"]),
             ([backwards], ["back.csv", "line 73, column t_s", "does not increase"]),
             ([no_t], ["no_t.csv", "t_s"]),
             ([ok, "--play"], ["ok.csv", "--play"]),
             ([ok, "--loss", "huber"], ["--loss"])]
    for args, words in cases:
        rc, _, err = run_cli(["identify", *args, "--out", tmp_path / "m.json"], capsys)
        assert rc == 2, (args, err)
        assert len(err.strip().splitlines()) == 1 and all(w in err for w in words), err
    assert not (tmp_path / "m.json").exists()


def test_acquire_continuous_bad_options_exit_2(tmp_path, capsys, fast_rig):
    out = tmp_path / "s.csv"
    (tmp_path / "r.toml").write_text("[gimbal]\nrange_deg = [[-12, 12], [-12, 12]]\n")
    cases = [
        (["--duration-s", "30"], "--duration-s"),                            # stop-and-go has no budget
        (["--continuous", "--approach", "direct"], "--approach"),
        (["--continuous", "--settle-ms", "100"], "--settle-ms"),
        (["--continuous", "--duration-s", "0.5"], "--duration-s"),            # not even one pose fits
        (["--continuous", "--pattern", "grid:15:3", "--rig-config", tmp_path / "r.toml"], "outside the rig range"),
    ]
    for extra, word in cases:
        rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--out", out, *extra], capsys)
        assert rc == 2, (extra, err)
        assert word in err and len(err.strip().splitlines()) == 1, err
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "emulator", "--sim-platform-lag-ms", "40", "--continuous",
                          "--out", out], capsys)
    assert rc == 2 and "--sim-platform-lag-ms" in err
    assert not out.exists() and not fast_rig[0]                          # nothing opened or written


def test_sim_platform_lag_delays_the_platform_encoder():
    """The platform count of a telemetry frame is that of the yaw LAG_S earlier (gimbals: now)."""
    rigs = {lag: SimRig(sim_axes=HIDDEN, realtime=False, platform_lag_s=lag) for lag in (0.0, LAG_S)}
    phis = {}
    for lag, rig in rigs.items():
        with rig:
            with rig.homing():                  # protocol 2: ZERO in the homing state,
                rig.zero()
            rig.set_bounds((-40, 40), (-40, 40))  # bounds before ENABLE
            rig.enable()
            out = []
            for k in range(150):
                rig.send_setpoint(0.1 * k, 0.05 * k)
                rig.advance(0.01)
                out.append(rig.telemetry().phi_deg)
            phis[lag] = np.array(out)
    # the lagged record is the undelayed one 4 frames later (within one platform count)
    assert np.max(np.abs(phis[LAG_S][50:] - phis[0.0][46:-4])) <= 360 / 4096 + 1e-9
    assert np.max(np.abs(phis[LAG_S][50:] - phis[0.0][50:])) > 0.3


def test_continuous_on_emulator_lag_near_zero(emulator_built, tmp_path, capsys, monkeypatch):
    """Real firmware under simavr (real time, ~8 s of sweep): all three encoders are latched in the same
    loop, so the estimated lag is ~0; the axes come out sensibly; the gimbals follow their commands
    (safety H53: a free gimbal behind its command is not braked)."""
    import hil.serial_rig as S

    out, model = tmp_path / "session.csv", tmp_path / "model.json"
    seen, telemetry = [], S.SerialRig.telemetry
    monkeypatch.setattr(S.SerialRig, "telemetry", lambda self, timeout_s=1.0: seen.append(telemetry(self, timeout_s)) or seen[-1])
    rc, stdout, err = run_cli(["acquire", "--no-envelope", "--rig", "emulator", "--home", "--confirm", "--sim-axes", ",".join(map(str, HIDDEN)),
                               "--pattern", "grid:15:3", "--continuous", "--duration-s", 8, "--out", out], capsys)
    assert rc == 0, err
    # at most 0.65-1.25 deg in 14 runs; braked again and again, a free gimbal fell 3 deg behind (docs/notes/current-brake.md)
    lag = max(max(abs(t.psi_deg - t.psi_cmd_deg), abs(t.theta_deg - t.theta_cmd_deg)) for t in seen if t.enabled)
    assert lag < 2.0, lag
    s = read_session(out)
    d = np.diff(s.t_s)
    # every 100 Hz frame of the firmware's clock (a loaded machine slows the emulator below real time, so
    # the 8 s of the host's clock hold fewer of them: counted against the firmware's own span)
    span = s.t_s[-1] - s.t_s[0]
    assert np.all(d > 0) and abs(np.median(d) - 0.01) < 1e-3 and s.n >= 0.97 * span / 0.01 and s.n > 400, (s.n, span)
    assert out.read_text().startswith("# rig_id: emulator\n")
    rc, stdout, err = run_cli(["identify", out, "--out", model], capsys)
    assert rc == 0, err
    acq = json.loads(model.read_text())["fit"]["acquisition"]
    m = PatientModel.load(model)
    e = _errors(m)
    print(f"emulator continuous: {s.n} rows, lag {1e3 * acq['lag_s']:.2f} ms, errors {e[0]:.3f} / {e[1]:.3f} deg, "
          f"95 % cones {m.ttj_ci95_deg:.3f} / {m.stj_ci95_deg:.3f} deg")
    assert abs(acq["lag_s"]) < 0.005, acq
    # 0.2-0.75 deg on a quiet machine, 1.09 deg once on a loaded one (8 s of sweep; its cones are too
    # narrow here: docs/notes/continuous-emulator.md)
    assert max(e) < 1.5, e


def test_resting_rows_can_be_left_out_of_a_continuous_fit(monkeypatch):
    """``max_rest_weight`` (default 0.5) leaves out the rows where a gimbal waits in its count (refit
    from the all-row solution) and says how many; too few calm rows, or calm rows that determine the
    axes much worse (sandwich sd > 2x): every row is used."""
    import identification.continuous as cont
    from identification.continuous import identify_continuous, telemetry_from_session

    rig = SimRig(sim_axes=HIDDEN, realtime=False, platform_lag_s=LAG_S)
    tm = telemetry_from_session(acquire_continuous(rig, parse_pattern("grid:20:2"), None, duration_s=20, echo=None))
    few = identify_continuous(tm, lag_s=LAG_S, max_rest_weight=0.5)["identification"]   # 13 % calm: too few
    few_acq = few.model.extra["fit"]["acquisition"]
    assert few_acq["rest_rows_excluded"] == 0
    # kept resting rows are said to make the sd doubtful, in the model and in identify's summary
    assert few_acq["resting_rows_kept"] > 0.8 * few_acq["rows_used"] and "sd may be too small" in few_acq["caution"]
    from identification.report_text import summary
    assert "caution:" in summary(few, "test")
    monkeypatch.setattr(cont, "MIN_KEPT_FRACTION", 0.05)
    full = identify_continuous(tm, lag_s=LAG_S, max_rest_weight=None)["identification"].model.extra["fit"]["acquisition"]
    # 13 % calm rows do not determine the axes (their refit wanders ~30 deg off): the all-row fit stays
    guarded = identify_continuous(tm, lag_s=LAG_S, max_rest_weight=0.5)["identification"]
    assert guarded.model.extra["fit"]["acquisition"]["rest_rows_excluded"] == 0
    assert max(_errors(guarded.model)) < 0.5
    monkeypatch.setattr(cont, "CALM_SD_RATIO", 1e6)                     # without the guard: it does wander
    calm = identify_continuous(tm, lag_s=LAG_S, max_rest_weight=0.5)["identification"]
    acq = calm.model.extra["fit"]["acquisition"]
    assert full["rest_rows_excluded"] == 0 and acq["rest_rows_excluded"] > 100
    assert acq["rows_used"] + acq["rest_rows_excluded"] == full["rows_used"]
    assert acq["resting_rows_kept"] == 0 and "caution" not in acq          # the resting rows were left out
    assert max(_errors(calm.model)) > 1.0
