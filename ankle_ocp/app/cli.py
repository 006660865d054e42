"""The ``ankle-ocp`` command: identify ankle axes, plan therapy about them, run it on the rig.

Each sub-command module (``cli_*`` in :mod:`ankle_ocp.app`) has a ``register(subparsers)``
function; :data:`COMMANDS` lists them in ``--help`` order. Errors
become exit codes here and nowhere else: :class:`~ankle_ocp.errors.BadInput` → 2,
:class:`~ankle_ocp.errors.SolverFailure` → 3, Ctrl-C → 130, SIGTERM → 143, SIGHUP → 3; no traceback reaches the user.
"""
from __future__ import annotations

import argparse
import sys

from ankle_ocp import __version__
from ankle_ocp.app import (cli_design, cli_identify, cli_model, cli_plan, cli_rig, cli_simulate, cli_study,
                           cli_workflow)
from ankle_ocp.errors import AnkleOcpError, Terminated

#: the sub-command modules; order is the order in ``--help``
COMMANDS = (cli_simulate, cli_identify, cli_plan, cli_rig, cli_model, cli_workflow, cli_design, cli_study)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own errors are bad input: exit 2
        self.print_usage(sys.stderr)
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ankle-ocp", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"ankle-ocp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for module in COMMANDS:
        module.register(sub)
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
