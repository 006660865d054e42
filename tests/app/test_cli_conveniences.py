"""The command line meets argparse users' expectations: suggestions, session folders as inputs,
output names that match what is written, the workflow first in --help, missing serial ports listed."""
import argparse

import numpy as np
import pytest
from serial.tools import list_ports

from ankle_ocp.app.cli import build_parser
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.runlog import read_run_log
from ankle_ocp.formats.plan import Plan, read_plan, samples_hash, write_plan
from tests.conftest import run_cli

AXES = "12,75,38,26"
SHORT = ('rest_s = 0.5\n[rom_deg]\ndf = 20\npf = 40\ninv = 30\nev = 15\n'
         '[[exercise]]\nkind = "dfpf"\ndf_deg = 3\npf_deg = 3\nreps = 1\nmax_speed_dps = 20\n')


def test_mistyped_commands_and_choices_get_the_nearest_one(capsys):
    rc, _, err = run_cli(["identfy", "x.csv"], capsys)
    assert rc == 2 and "did you mean 'identify'?" in err and "Traceback" not in err
    rc, _, err = run_cli(["export-urdf", "m.json", "--out", "m.urdf", "--form", "rp"], capsys)
    assert rc == 2 and "did you mean 'rpy'?" in err
    rc, _, err = run_cli(["zzzz"], capsys)
    assert rc == 2 and "did you mean" not in err


def test_help_opens_with_the_five_step_workflow(capsys):
    rc, out, _ = run_cli(["--help"], capsys)
    assert rc == 0
    body = out.split("\n\n")[1].splitlines()                      # right after the usage line
    steps = [ln.split()[2] for ln in body if ln.strip()[:2] in {f"{k}." for k in range(1, 6)}]
    assert steps == ["home", "session", "plan", "run", "report"]
    assert "registered" not in out


def test_every_option_of_every_command_has_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = [(name, a.option_strings or a.dest) for name, p in sub.choices.items() for a in p._actions
               if not a.help]
    assert missing == []
    sim = sub.choices["simulate"]
    assert all(a.help for a in sim._actions if set(a.option_strings) & {"--side", "--seed"})


def test_a_session_folder_is_accepted_where_its_file_is_meant(tmp_path, capsys, fast_rig):
    d = tmp_path / "patient"
    rc, _, err = run_cli(["simulate", "--axes", AXES, "--out", f"{d}/"], capsys)
    assert rc == 0, err
    rc, _, err = run_cli(["identify", d], capsys)                  # reads DIR/session.csv, writes DIR/model.json
    assert rc == 0 and (d / "model.json").is_file(), err
    (d / "protocol.toml").write_text(SHORT)
    rc, _, err = run_cli(["plan", d, "--quiet"], capsys)            # the folder's model and protocol
    assert rc == 0 and (d / "plan.csv").is_file(), err
    assert read_plan(d / "plan.csv").duration < 15                  # the short protocol, not the default one
    rc, _, err = run_cli(["run", d, "--rig", "sim", "--sim-axes", AXES], capsys)
    assert rc == 0 and (d / "run_log.csv").is_file(), err
    empty = tmp_path / "empty"
    empty.mkdir()
    rc, _, err = run_cli(["plan", empty], capsys)
    assert rc == 2 and "without model.json" in err and "identify" in err
    rc, _, err = run_cli(["identify", d / "session.csv"], capsys)
    assert rc == 2 and "--out" in err and "is required" in err
    rc, _, err = run_cli(["design", "--model", empty, "--out", tmp_path / "p.csv"], capsys)
    assert rc == 2 and "without model.json" in err


def test_an_output_named_for_another_kind_is_refused_unless_forced(tmp_path, capsys):
    rc, _, err = run_cli(["simulate", "--axes", AXES, "--out", tmp_path / "s.csv"], capsys)
    assert rc == 0, err
    rc, _, err = run_cli(["identify", tmp_path / "s.csv", "--out", tmp_path / "model.csv"], capsys)
    assert rc == 2 and "model JSON" in err and ".json" in err and "--force" in err
    assert not (tmp_path / "model.csv").exists()
    rc, _, err = run_cli(["identify", tmp_path / "s.csv", "--out", tmp_path / "model.csv", "--force"], capsys)
    assert rc == 0 and (tmp_path / "model.csv").read_text().lstrip().startswith("{")
    rc, _, err = run_cli(["export-urdf", tmp_path / "model.csv", "--out", tmp_path / "m.xml"], capsys)
    assert rc == 2 and ".urdf" in err


def test_a_missing_serial_port_lists_the_ports_there_are(tmp_path, capsys):
    rc, _, err = run_cli(["acquire", "--rig", "/dev/ttyNOPE7", "--out", tmp_path / "s.csv"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "/dev/ttyNOPE7" in err
    ports = sorted(p.device for p in list_ports.comports())
    assert (", ".join(ports) in err) if ports else "no serial port is present" in err
    assert not (tmp_path / "s.csv").exists()


def test_a_misspelt_column_is_named_with_its_likely_meaning(tmp_path, capsys):
    log = tmp_path / "run.csv"
    log.write_text("t_s,psi_cmd_deg,theta_cmd_dg,psi_deg,theta_deg,phi_deg,fault\n0,0,0,0,0,0,0\n")
    with pytest.raises(BadInput) as exc:
        read_run_log(log)
    assert "missing column 'theta_cmd_deg'" in str(exc.value) and "'theta_cmd_dg' meant to be" in str(exc.value)


def test_a_plan_with_tiny_negative_angles_keeps_its_hash_through_the_file(tmp_path):
    t = np.arange(5) * 0.01
    joint = np.zeros((5, 2))
    joint[2] = [-1e-12, 3e-11]
    plan = Plan(t, np.zeros((5, 3)), joint, ["rest"] * 5, 0.01)
    write_plan(plan, tmp_path / "p.csv")
    assert "-0.000000000" not in (tmp_path / "p.csv").read_text()
    assert samples_hash(read_plan(tmp_path / "p.csv")) == samples_hash(plan)
