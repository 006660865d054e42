"""The ``ankle-ocp`` command: identify ankle axes, plan therapy about them, run it on the rig.

Each sub-command module (``cli_*`` in :mod:`ankle_ocp.app`) has ``register(subparsers)``
functions; :data:`COMMANDS` lists them in ``--help`` order (the clinician's workflow first). Errors
become exit codes here and nowhere else: :class:`~ankle_ocp.errors.BadInput` → 2,
:class:`~ankle_ocp.errors.SolverFailure` → 3, Ctrl-C → 130, SIGTERM → 143, SIGHUP → 3; no traceback reaches the user.
"""
from __future__ import annotations

import argparse
import difflib
import re
import sys

from ankle_ocp import __version__
from ankle_ocp.app import (cli_db, cli_design, cli_identify, cli_model, cli_patient, cli_plan, cli_progress, cli_rig,
                           cli_rom, cli_session, cli_simulate, cli_study, cli_workflow)
from ankle_ocp.errors import AnkleOcpError, Terminated

#: the sub-commands' registrations, in ``--help`` order: the clinician's workflow first
COMMANDS = (cli_rig.register_home, cli_session.register, cli_plan.register, cli_rig.register_run,
            cli_workflow.register_report, cli_rom.register, cli_workflow.register_demo, cli_rig.register_acquire,
            cli_identify.register, cli_design.register, cli_simulate.register, cli_model.register, cli_study.register,
            cli_patient.register, cli_progress.register, cli_db.register)


#: what ``ankle-ocp --help`` opens with: the clinic's workflow, one command per step
WORKFLOW = """\
Identify a patient's ankle axes on the rig, plan therapy about them, run it. The workflow, with the
foot strapped at neutral, into the patient's session folder DIR:
  1. ankle-ocp home --rig /dev/ttyACM0                confirm neutral, zero the rig's encoders
  2. ankle-ocp session --rig /dev/ttyACM0 --out DIR   designed acquisition, two stages -> DIR/model.json
  3. ankle-ocp plan DIR                               therapy about the ankle's axes   -> DIR/plan.csv
  4. ankle-ocp run DIR --rig /dev/ttyACM0             on the rig                       -> DIR/run_log.csv
  5. ankle-ocp report DIR                             one page for the file            -> DIR/report.html
Between 2 and 3, if the ROM is to be measured: ankle-ocp rom DIR --rig /dev/ttyACM0 (end-feel), then a
clinician's rom --accept, then plan DIR --rom-from DIR/rom_assessment.json.
On the digital twin: --rig sim; add --confirm to home, --sim-fast --home --confirm to session and run
(each --rig sim is a new simulated board, homed in its own connection, on simulated time).
'ankle-ocp demo' runs all five on a synthetic patient."""


def did_you_mean(message: str) -> str:
    """argparse's "invalid choice: 'identfy' (choose from ...)" with the nearest valid choice appended."""
    m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
    if not m:
        return message
    choices = [c.strip().strip("'") for c in m.group(2).split(",")]     # quoted or not, by Python version
    near = difflib.get_close_matches(m.group(1), choices, n=1, cutoff=0.6)
    return f"{message}; did you mean {near[0]!r}?" if near else message


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own errors are bad input: exit 2
        message = did_you_mean(message)
        self.print_usage(sys.stderr)
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ankle-ocp", description=WORKFLOW, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"ankle-ocp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for register in COMMANDS:
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
        return int(rc or 0)
    except AnkleOcpError as exc:
        sys.stderr.write(f"ankle-ocp {args.command}: {exc}\n")
        return exc.exit_code
    except Terminated as exc:            # SIGTERM / SIGHUP while the rig moved (hil.faultstop)
        sys.stderr.write(f"ankle-ocp {args.command}: {exc} (soft stop done, motors stopped; rows so far kept)\n")
        return exc.exit_code
    except KeyboardInterrupt:
        sys.stderr.write(f"ankle-ocp {args.command}: interrupted (motors stopped)\n")
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
