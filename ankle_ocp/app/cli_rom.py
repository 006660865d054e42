"""``ankle-ocp rom``: the patient's passive range of motion as the rig measures it, and the
clinician's acceptance of it.

    ankle-ocp rom MODEL.json|DIR --rig sim|emulator|SERIAL_PORT [--cap DF,PF,INV,EV] [--directions DF,PF,INV,EV]
                  [--home [--confirm]] [--out rom_assessment.json]
    ankle-ocp rom --accept rom_assessment.json --by NAME [--confirm]

The options as a :class:`~ankle_ocp.app.pipeline.RomRequest` (the stage :func:`~ankle_ocp.app.pipeline.rom`);
``--accept`` is :func:`~ankle_ocp.app.pipeline.accept_rom` after the clinician's confirmation.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from ankle_ocp.app.cli_rig import _common, _home_first, rig_spec
from ankle_ocp.app.cliutil import Display, positive
from ankle_ocp.app.pipeline import Controls, Outcome, RomRequest, accept_rom, rom
from ankle_ocp.app.pipeline.roms import FILE_NAME, MAX_SPEED_DPS
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.rom_assessment import read_assessment
from ankle_ocp.rom import Rom
from hil.executor import RunAborted
from hil.rom_assess import DEFAULT_CAP, DIRECTIONS, MARGIN_A, SPEED_DPS

HELP = f"""\
With the foot strapped at neutral and a model of its axes: for each direction (DF, PF about the
model's TTJ, INV, EV about its STJ) the rig moves slowly ({SPEED_DPS:g} deg/s) from neutral until a
motor's current rises {MARGIN_A:g} A over its free-motion level (the tissues resisting) or the cap is
reached, backs off the way it came and returns to neutral. The angle where the current began to rise
is the end of the passive range in that direction. Written to {FILE_NAME} (the session folder's when
MODEL is a folder). It is the protocol's ROM only after a clinician accepts it:
  ankle-ocp rom --accept {FILE_NAME} --by NAME     (then: ankle-ocp plan DIR --rom-from {FILE_NAME})
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rom", help="measure the passive range of motion (end-feel) on the rig; accept it",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", nargs="?", metavar="MODEL.json", help="the patient's model, or a session folder")
    p.add_argument("--out", metavar="FILE.json", default=None, help=f"assessment to write (default: {FILE_NAME} "
                                                                     "beside the model)")
    p.add_argument("--cap", default=DEFAULT_CAP.text(), metavar="DF,PF,INV,EV",
                   help=f"hard cap of each direction (deg, default {DEFAULT_CAP.text()}): never moved past it")
    p.add_argument("--directions", default=",".join(DIRECTIONS), metavar="DF,PF,INV,EV",
                   help="which directions, in this order (default all four)")
    p.add_argument("--speed-dps", type=positive, default=SPEED_DPS,
                   help=f"joint speed (deg/s, default {SPEED_DPS:g}, at most {MAX_SPEED_DPS:g})")
    p.add_argument("--side", choices=("right", "left"), default=None,
                   help="sim/emulator: the simulated foot (default: the model's)")
    p.add_argument("--rig-id", default=None, help="id of this rig (default: sim, emulator or serial:PORT)")
    p.add_argument("--accept", metavar="FILE.json", default=None,
                   help="a clinician accepts this assessment as the patient's ROM (nothing moves)")
    p.add_argument("--by", default=None, help="--accept: who accepts it (recorded in the file)")
    _common(p)
    p._option_string_actions["--rig"].required = False     # (--accept moves nothing: no rig)
    p.set_defaults(func=rom_cmd)


def _directions(text: str) -> tuple[str, ...]:
    return tuple(x.strip().upper() for x in text.split(",") if x.strip())


def rom_cmd(args: argparse.Namespace) -> int:
    if args.accept is not None:
        return _accept(args)
    if args.model is None:
        raise BadInput("give the patient's MODEL.json or session folder (or --accept FILE)", where="MODEL")
    if args.rig is None:
        raise BadInput("is required: sim, emulator or the rig's serial port", where="--rig")
    req = RomRequest(args.model, rig_spec(args, _home_first(args)), args.out, Rom.parse(args.cap, "--cap"),
                     _directions(args.directions), args.speed_dps, args.current_limit_a, args.force)
    with Display("rom") as shown:
        res = rom(replace(req, controls=Controls(**shown.callbacks())))
    if res.outcome is not Outcome.COMPLETED:
        raise RunAborted(res.message)
    print(f"measured ROM -> {res.path} (not the protocol's ROM until accepted: ankle-ocp rom --accept {res.path} "
          "--by NAME)")
    return 0


def _accept(args: argparse.Namespace) -> int:
    if args.model is not None:
        raise BadInput("--accept takes the assessment file alone (nothing is measured)", where="MODEL")
    if not args.by or not args.by.strip():
        raise BadInput("say who accepts it (recorded in the file)", where="--by")
    doc = read_assessment(args.accept)
    rom_deg = doc["rom_deg"]
    text = ", ".join(f"{k.upper()} {rom_deg[k]:.1f} deg" if rom_deg[k] is not None else f"{k.upper()} not measured"
                     for k in ("df", "pf", "inv", "ev"))
    if not args.confirm and doc.get("accepted") is None:
        if not sys.stdin.isatty():
            raise BadInput("no terminal to confirm at: read the figures, then give --confirm", where="--confirm")
        print(f"Measured passive ROM ({doc['model']}, {doc['measured_on']}): {text}")
        if input("Type 'accept' to use it as this patient's ROM: ").strip().lower() != "accept":
            raise BadInput("not accepted (nothing changed)", file=args.accept)
    accept_rom(args.accept, args.by)
    print(f"accepted by {args.by.strip()}: {text} -> {args.accept}")
    return 0
