"""``ankle-ocp rom``: the patient's passive range of motion as the rig measures it, and the
clinician's acceptance of it.

    ankle-ocp rom MODEL.json|DIR --rig sim|emulator|SERIAL_PORT [--cap DF,PF,INV,EV] [--directions DF,PF,INV,EV]
                  [--home [--confirm]] [--out rom_assessment.json]
    ankle-ocp rom --accept rom_assessment.json --by NAME [--confirm]

The measurement is :func:`hil.rom_assess.assess_rom`; the file :mod:`ankle_ocp.formats.rom_assessment`
(``plan --rom-from`` uses an accepted one as the protocol's ROM).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ankle_ocp.app.cli_rig import _common, _home_first, _homing, _rig_id, _rig_kwargs
from ankle_ocp.app.cliutil import output_path, positive
from ankle_ocp.app.session_folder import standard_input
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.rom_assessment import accept, assessment_dict, read_assessment, write_assessment
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel, check_physical, model_hash, today
from ankle_ocp.rom import Rom
from hil import rig as rigs
from hil.homing import ZeroStore, zero_checked
from hil.rom_assess import DEFAULT_CAP, DIRECTIONS, MARGIN_A, SPEED_DPS, assess_rom

FILE_NAME = "rom_assessment.json"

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
    p.add_argument("--speed-dps", type=positive, default=SPEED_DPS, help=f"joint speed (deg/s, default {SPEED_DPS:g})")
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
    names = tuple(x.strip().upper() for x in text.split(",") if x.strip())
    bad = [n for n in names if n not in DIRECTIONS]
    if not names or bad or len(set(names)) != len(names):
        raise BadInput(f"expected some of {','.join(DIRECTIONS)}, each once, got {text!r}", where="--directions")
    return names


def rom_cmd(args: argparse.Namespace) -> int:
    if args.accept is not None:
        return _accept(args)
    if args.model is None:
        raise BadInput("give the patient's MODEL.json or session folder (or --accept FILE)", where="MODEL")
    if args.rig is None:
        raise BadInput("is required: sim, emulator or the rig's serial port", where="--rig")
    model_path = standard_input(args.model, "model")
    model = check_physical(PatientModel.load(model_path), str(model_path))
    cap = Rom.parse(args.cap, "--cap")
    directions = _directions(args.directions)
    out = output_path(args.out or model_path.parent / FILE_NAME, args.force, "--out", kind="rom assessment")
    if args.side is None and args.rig in rigs.SIM_SPECS:
        args.side = model.side                 # the simulated foot is the model's unless --side says
    axes, kw = _rig_kwargs(args)
    limits = RigLimits.load(args.rig_config)
    confirm = _home_first(args)
    rig = rigs.open_rig(args.rig, axes, **kw)
    with zero_checked(rig, ZeroStore(args.state_dir), _rig_id(args), "rom", **_homing(args, confirm)):
        res = assess_rom(rig, model, model_name=model_path.name, limits=limits, cap=cap, directions=directions,
                         speed_dps=args.speed_dps, current_limit_a=args.current_limit_a, echo=print)
    write_assessment(assessment_dict(res, model_file=str(model_path), model_hash=model_hash(model),
                                     rig_id=_rig_id(args), measured_on=today()), out)
    print(f"measured ROM -> {out} (not the protocol's ROM until accepted: ankle-ocp rom --accept {out} --by NAME)")
    return 0


def _accept(args: argparse.Namespace) -> int:
    if args.model is not None:
        raise BadInput("--accept takes the assessment file alone (nothing is measured)", where="MODEL")
    if not args.by or not args.by.strip():
        raise BadInput("say who accepts it (recorded in the file)", where="--by")
    doc = read_assessment(args.accept)
    if doc.get("accepted") is not None:
        raise BadInput(f"already accepted by {doc['accepted'].get('by')} on {doc['accepted'].get('on')}",
                       file=args.accept, where="field accepted")
    rom = doc["rom_deg"]
    text = ", ".join(f"{k.upper()} {rom[k]:.1f} deg" if rom[k] is not None else f"{k.upper()} not measured"
                     for k in ("df", "pf", "inv", "ev"))
    if not args.confirm:
        if not sys.stdin.isatty():
            raise BadInput("no terminal to confirm at: read the figures, then give --confirm", where="--confirm")
        print(f"Measured passive ROM ({doc['model']}, {doc['measured_on']}): {text}")
        if input("Type 'accept' to use it as this patient's ROM: ").strip().lower() != "accept":
            raise BadInput("not accepted (nothing changed)", file=args.accept)
    write_assessment(accept(doc, args.by.strip(), today()), Path(args.accept))
    print(f"accepted by {args.by.strip()}: {text} -> {args.accept}")
    return 0
