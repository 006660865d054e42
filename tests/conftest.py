import numpy as np
import pytest

from ankle_ocp.app.cli import main
from ankle_ocp.app.workflow import run_demo
from ankle_ocp.model import DEFAULT_POSITIONS, PatientModel
from hil import rig as rigs
from hil.emulator_rig import EMULATOR_BIN, EmulatorRig, build_emulator
from hil.homing import STATE_DIR_ENV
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
}


def pytest_collection_modifyitems(config, items):
    """Mark every test that runs the real firmware under simavr (it asks for ``emulator_built``,
    directly or through another fixture) ``emulator``, and the long ones of ``SLOW`` ``slow``."""
    for item in items:
        if "emulator_built" in item.fixturenames:
            item.add_marker(pytest.mark.emulator)
        if item.nodeid.split("[")[0] in SLOW:
            item.add_marker(pytest.mark.slow)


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
def demo(tmp_path_factory):
    """One ``ankle-ocp demo`` (sim, shortened protocol) for every test that reads a whole session folder."""
    return run_demo(tmp_path_factory.mktemp("demo") / "session", rig="sim", short=True, quiet=True)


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
