"""The ``ankle-ocp`` command: identify ankle axes, plan therapy about them, run it on the rig.

Each sub-command module (``cli_*`` in :mod:`ankle_ocp.app`) has ``register(subparsers)``
functions; :data:`COMMANDS` lists them in ``--help`` order (the clinician's workflow first). A
command imports only its own module (``ankle-ocp progress`` none of the pipeline's: a command's
start is Python, argparse and what it uses); ``--help`` and an unknown command import them all. Errors
become exit codes here and nowhere else: :class:`~ankle_ocp.errors.BadInput` → 2,
:class:`~ankle_ocp.errors.SolverFailure` → 3, Ctrl-C → 130, SIGTERM → 143, SIGHUP → 3; no traceback reaches the user.
"""
from __future__ import annotations

import argparse
import difflib
import importlib
import re
import sys

from ankle_ocp import __version__
from ankle_ocp.errors import AnkleOcpError, Terminated

#: the sub-commands in ``--help`` order, the clinician's workflow first: (module of ankle_ocp.app, its
#: registration function, the commands it registers); a test checks each registers exactly those
COMMANDS = (("cli_rig", "register_home", ("home",)), ("cli_session", "register", ("session",)),
            ("cli_plan", "register", ("plan",)), ("cli_rig", "register_run", ("run",)),
            ("cli_workflow", "register_report", ("report",)), ("cli_rom", "register", ("rom",)),
            ("cli_workflow", "register_demo", ("demo",)), ("cli_rig", "register_acquire", ("acquire",)),
            ("cli_identify", "register", ("identify",)), ("cli_design", "register", ("design",)),
            ("cli_simulate", "register", ("simulate",)), ("cli_model", "register", ("export-urdf", "export-osim")),
            ("cli_study", "register", ("study",)), ("cli_patient", "register", ("patient",)),
            ("cli_progress", "register", ("progress",)), ("cli_db", "register", ("db",)),
            ("cli_serve", "register", ("serve",)))
NAMES = tuple(name for _, _, names in COMMANDS for name in names)


#: what ``ankle-ocp --help`` opens with: the clinic's workflow, one command per step
WORKFLOW = """\
Identify a patient's ankle axes on the rig, plan therapy about them, run it. The workflow, with the
foot strapped at neutral, into the patient's session folder DIR:
  1. ankle-ocp home --rig /dev/ttyACM0                confirm neutral, zero the rig's encoders
  2. ankle-ocp session --rig /dev/ttyACM0 --out DIR   designed acquisition, staged     -> DIR/model.json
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


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line: every command, or only the command ``only`` (the one being run; ``""``:
    none, for ``--version``), whose module alone is then imported."""
    parser = _Parser(prog="ankle-ocp", description=WORKFLOW, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"ankle-ocp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for module, register, names in COMMANDS:
        if only is None or only in names:
            getattr(importlib.import_module(f"ankle_ocp.app.{module}"), register)(sub)
    return parser


def chosen(argv: list[str]) -> str | None:
    """The command ``argv`` runs, when it names one (``""`` for ``--version`` alone); None: build them all."""
    if argv and argv[0] in NAMES:
        return argv[0]
    return "" if argv[:1] == ["--version"] else None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(chosen(argv))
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
