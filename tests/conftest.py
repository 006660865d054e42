import fcntl
import pickle
from pathlib import Path

import numpy as np
import pytest

from ankle_ocp.app.cli import main
from ankle_ocp.app.workflow import run_demo
from ankle_ocp.model import DEFAULT_POSITIONS, PatientModel
from hil import rig as rigs
from hil.emulator_rig import EMULATOR_BIN, EmulatorRig, build_emulator
from ankle_ocp.state import STATE_DIR_ENV
from ankle_ocp.formats.plan import summary_path, write_plan, write_summary
from ankle_ocp.limits import RigLimits
from tests.helpers import fast_sim_factory
from trajectories.planner import plan_protocol
from trajectories.protocol import Protocol


#: tests slower than a few seconds that do not run the emulator (``make test-fast`` leaves them out)
SLOW = {
    "tests/hil/test_continuous.py::test_continuous_sim_end_to_end_recovers_axes_and_lag",
    "tests/hil/test_continuous.py::test_resting_rows_can_be_left_out_of_a_continuous_fit",
    "tests/hil/test_acquire_uncertainty.py::test_rig_acquired_uncertainty_is_calibrated",
    "tests/identification/test_fit_anatomy.py::test_identify_over_the_anatomical_range",
    "tests/app/test_help_workflow.py::test_the_help_workflow_typed_on_the_twin_succeeds",
    "tests/app/test_study.py::test_the_session_arm_is_the_session_a_clinician_runs",
    "tests/app/test_staged_session.py::test_a_staged_session_goes_on_while_the_cones_are_wide_and_stops_at_the_target",
    "tests/app/test_staged_session.py::test_a_short_budget_ends_in_a_joint_fit_of_every_stage",
    "tests/app/test_staged_session.py::test_a_stopped_session_is_resumed_from_the_stages_written",
    "tests/app/record/test_refinement_record.py::test_a_session_with_a_patient_is_registered_with_every_stage",
    "tests/app/test_cli_session.py::test_second_stage_at_the_default_budget_is_reachable_and_driven",
    "tests/hil/test_rom_assess.py::test_cli_rom_then_accept_then_plan_from_it",
    "tests/app/test_study.py::test_a_worker_killed_mid_study_costs_only_its_task",
    "tests/identification/test_sequential.py::test_cli_two_stage_adds_the_first_session",
    "tests/app/test_workflow.py::test_demo_continuous_acquires_telemetry_and_identifies_from_it",
    "tests/app/test_staged_session.py::test_the_command_says_why_a_staged_session_stopped",
    "tests/hil/test_faultstop.py::test_acquire_on_a_real_full_tmpfs_keeps_whole_samples",
    "tests/app/test_cli_session.py::test_force_keeps_recorded_sessions_and_ctrl_c_names_the_stage",
    "tests/app/test_study.py::test_tiny_study_rows_summary_and_resume",
    "tests/hil/test_envelope.py::test_decomposition_is_the_chain_and_the_envelopes_figures",
    "tests/identification/test_revisits.py::test_identify_counts_a_revisited_pose_once",
    "tests/identification/test_continuous.py::test_lag_estimated_and_compensated",
    "tests/app/test_pipeline.py::test_the_librarys_defaults_are_the_commands",
    "tests/app/record/test_record_pipeline.py::test_the_clinics_day_on_the_twin",
    "tests/hil/test_current_limit.py::test_free_motion_never_trips_the_limit_over_a_long_therapy",
    "tests/app/test_cli_run_binding.py::test_edited_plan_is_refused_before_anything_moves",
    "tests/hil/test_rom_assess.py::test_the_measured_rom_is_within_a_degree_of_the_feet_and_each_direction_ends_unloaded_at_neutral",
}


def pytest_collection_modifyitems(config, items):
    """Mark every test that runs the real firmware under simavr (it asks for ``emulator_built``,
    directly or through another fixture) ``emulator``, and the long ones of ``SLOW`` ``slow``."""
    seen = set()
    for item in items:
        if "emulator_built" in item.fixturenames:
            item.add_marker(pytest.mark.emulator)
        if item.nodeid.split("[")[0] in SLOW:
            item.add_marker(pytest.mark.slow)
            seen.add(item.nodeid.split("[")[0])
    # a renamed test would silently fall back into the fast loop: every entry must name a test
    # (one named by a test file this run collected; a test not selected this run is still in its source)
    files = {item.nodeid.split("::")[0] for item in items}
    root = Path(str(config.rootpath))
    stale = sorted(n for n in SLOW - seen if n.split("::")[0] in files
                   and f"def {n.split('::')[-1]}(" not in (root / n.split("::")[0]).read_text(encoding="utf-8"))
    if stale:
        raise pytest.UsageError(f"tests/conftest.py SLOW names tests that do not exist: {', '.join(stale)}")


#: current-limit trips (back-off, sense fault) per test, gathered over the whole run: one in a test
#: not marked ``trips`` is a false trip (free motion tripped the limit), reported and failed
TRIPS: dict[str, list[str]] = {}


@pytest.fixture(autouse=True)
def count_current_limit_trips(request, monkeypatch):
    """Record every back-off and sense fault of the twin's firmware, and every one the host sees in
    a serial rig's telemetry (the real firmware under the emulator), against the running test."""
    from hil.serial_rig import SerialRig
    from hil.twin import firmware as twin_fw
    seen: list[str] = []
    start, latch, on_tm = twin_fw.Firmware._start_backoff, twin_fw.Firmware.latch, SerialRig._on_telemetry

    def start_backoff(self, i, c):
        seen.append(f"twin back-off {('psi', 'theta')[i]}")
        return start(self, i, c)

    def latch_fault(self, bits):
        if bits & 0x3000:
            seen.append("twin sense fault")
        return latch(self, bits)

    def on_telemetry(self, msg, now):
        on_tm(self, msg, now)
        tm = self._latest
        was = getattr(self, "_trip_seen", False)
        trip = tm is not None and (tm.backoff or bool(tm.fault & 0x3C00))
        if trip and not was:
            seen.append(f"firmware {'back-off' if tm.backoff else ', '.join(tm.fault_names)}")
        self._trip_seen = trip

    monkeypatch.setattr(twin_fw.Firmware, "_start_backoff", start_backoff)
    monkeypatch.setattr(twin_fw.Firmware, "latch", latch_fault)
    monkeypatch.setattr(SerialRig, "_on_telemetry", on_telemetry)
    yield
    if seen:
        meant = request.node.get_closest_marker("trips") is not None
        TRIPS[request.node.nodeid + (" [trips]" if meant else "")] = seen
        if not meant:
            pytest.fail(f"false current-limit trip in free motion: {', '.join(seen)}")


def pytest_testnodedown(node, error):
    """Under pytest-xdist each worker hands its trips to the controller, which reports the totals."""
    TRIPS.update(getattr(node, "workeroutput", {}).get("current_limit_trips", {}))


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    expected = {k: v for k, v in TRIPS.items() if k.endswith("[trips]")}
    false = {k: v for k, v in TRIPS.items() if not k.endswith("[trips]")}
    terminalreporter.write_line(f"current-limit trips: {sum(map(len, expected.values()))} in {len(expected)} tests meant "
                                f"to meet resistance; false trips (free motion): {sum(map(len, false.values()))}")
    for k, v in false.items():
        terminalreporter.write_line(f"  FALSE TRIP in {k}: {', '.join(v)}")


def pytest_sessionfinish(session, exitstatus):
    if hasattr(session.config, "workeroutput"):
        session.config.workeroutput["current_limit_trips"] = TRIPS
    if any(not k.endswith("[trips]") for k in TRIPS) and exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(scope="session", autouse=True)
def rig_state_dir(tmp_path_factory):
    """Every test keeps the host's rig records (confirmed zero, last pose) in a temporary directory."""
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.mktemp("rig-state")
        mp.setenv(STATE_DIR_ENV, str(path))
        yield path


@pytest.fixture
def paper_model() -> PatientModel:
    return PatientModel(10.0, 79.0, 42.0, 22.0, positions=DEFAULT_POSITIONS)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def run_cli(args, capsys):
    """Run the command line in-process; return (exit code, stdout, stderr)."""
    try:
        rc = main([str(a) for a in args])
    except SystemExit as exc:  # argparse errors
        rc = exc.code
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="session")
def demo(tmp_path_factory, worker_id):
    """One ``ankle-ocp demo`` (sim, shortened protocol) for every test that reads a whole session folder,
    made once per run: the first pytest-xdist worker to ask makes it, the others wait for it and read it."""
    if worker_id == "master":
        return run_demo(tmp_path_factory.mktemp("demo") / "session", rig="sim", short=True, quiet=True)
    root = tmp_path_factory.getbasetemp().parent / "demo"
    root.mkdir(exist_ok=True)
    made = root / "result.pickle"
    with open(root / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if made.exists():
            return pickle.loads(made.read_bytes())
        result = run_demo(root / "session", rig="sim", short=True, quiet=True)
        made.write_bytes(pickle.dumps(result))
        return result


@pytest.fixture(scope="session")
def emulator_built():
    """Build the firmware and the simavr emulator once per test session (``make -C hil emulator``).

    A build failure fails the emulator tests: they are never skipped, so CI cannot report them as
    passing without having run the real firmware.
    """
    build_emulator()
    return EMULATOR_BIN


@pytest.fixture
def fast_rig(monkeypatch):
    """Make ``--rig sim`` of ``ankle-ocp run/acquire`` a non-real-time SimRig (simulated clock), homed at
    its true neutral (``ankle-ocp home``'s procedure); returns the list of rigs made and a list of (t_s, callback) events to schedule on each of them."""
    made, events = [], []
    factory = fast_sim_factory(made, events)
    monkeypatch.setattr(rigs, "open_rig", factory)
    return made, events


@pytest.fixture
def rig(emulator_built):
    """A connected emulator rig (the real firmware on simavr) with the default patient."""
    r = EmulatorRig(sim_axes=(10, 79, 42, 22))
    r.connect()
    try:
        yield r
    finally:
        r.close()


@pytest.fixture(scope="module")
def plan_files(tmp_path_factory):
    """A short dfpf + inev plan (about 7 s) for the paper's axes, with its model and summary."""
    d = tmp_path_factory.mktemp("plan")
    model = PatientModel(10.0, 79.0, 42.0, 22.0)
    model.save(d / "model.json")
    proto = Protocol.from_dict({"rest_s": 0.3, "rom_deg": {"df": 20, "pf": 50, "inv": 35, "ev": 15},
                                "exercise": [{"kind": "dfpf", "df_deg": 8, "pf_deg": 10, "reps": 1, "max_speed_dps": 20},
                                             {"kind": "inev", "inv_deg": 8, "ev_deg": 6, "reps": 1, "max_speed_dps": 20}]})
    plan = plan_protocol(model, proto, RigLimits())
    plan.summary["model"] = str(d / "model.json")
    write_plan(plan, d / "plan.csv")
    write_summary(plan, summary_path(d / "plan.csv"))
    return d / "plan.csv", d / "model.json"
