"""``ankle-ocp export-urdf`` and ``export-osim``: the patient's ankle for robotics and biomechanics tools.

The URDF (pinocchio, ROS, roboticstoolbox, MuJoCo ...) and the OpenSim model carry the patient's
axes, hinge points, ROM as joint limits and the frame they are written in (ISB, Wu et al. 2002).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ankle_ocp.app.cliutil import output_path, positive
from ankle_ocp.app.session_folder import FILES
from ankle_ocp.model import PatientModel
from ankle_ocp.pinocchio_model import URDF_FORMS, to_urdf
from ankle_ocp.rom import Rom
from ankle_ocp.segments import BODY_MASS_KG, FOOT_LENGTH_M
from trajectories.protocol import DEFAULT_PROTOCOL, Protocol

NO_POSITIONS_WARNING = ("warning: the model has no identified hinge points (the session had no heel positions); "
                        "the paper's default hinge points are written: link lengths and heel position are not the "
                        "patient's")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="model JSON from identify, or a session folder (its model.json)")
    p.add_argument("--protocol", help="protocol TOML whose [rom_deg] gives the joint limits (default: the session "
                                      "folder's protocol.toml, else the default protocol: DF 20, PF 50, INV 35, EV 15)")
    p.add_argument("--rom", help="the patient's ROM DF,PF,INV,EV in degrees (overrides --protocol)")
    p.add_argument("--body-mass-kg", type=positive, default=BODY_MASS_KG,
                   help=f"body mass for the foot's inertia (de Leva 1996; default {BODY_MASS_KG:g} kg)")
    p.add_argument("--foot-length-mm", type=positive, default=FOOT_LENGTH_M * 1000,
                   help=f"heel-to-toe length for the foot's inertia (default {FOOT_LENGTH_M * 1000:g} mm)")
    p.add_argument("--force", action="store_true", help="overwrite an earlier export")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-urdf", help="write the identified ankle chain as a URDF",
                       description="Write the two-hinge chain (TTJ about T through b, STJ about S through c, heel "
                                   "frame) of MODEL.json as a URDF in metres, in the ISB frame of the tibia, with the "
                                   "patient's ROM as joint limits.")
    _common(p)
    p.add_argument("--out", required=True, help="URDF file to write (.urdf)")
    p.add_argument("--form", choices=URDF_FORMS, default="rpy",
                   help="rpy (default): each axis in its joint's origin rotation, <axis xyz='0 0 1'/>, read alike "
                        "by every URDF tool; axis: the unit axis in <axis> with frames aligned to the tibia's")
    p.set_defaults(func=run)


def load_inputs(args: argparse.Namespace) -> tuple[PatientModel, Rom, str]:
    """The model (a file, or a session folder's model.json) and the ROM (see the options' help)."""
    src = Path(args.model)
    protocol = args.protocol
    if src.is_dir():
        if protocol is None and (src / FILES["protocol"]).is_file():
            protocol = src / FILES["protocol"]
        src = src / FILES["model"]
    model = PatientModel.load(src)
    rom = Rom.parse(args.rom) if args.rom else Protocol.load(protocol or DEFAULT_PROTOCOL).rom
    return model, rom, str(src)


def warn_defaults(args: argparse.Namespace, model: PatientModel) -> None:
    if model.positions is None:
        print(f"ankle-ocp {args.command}: {NO_POSITIONS_WARNING}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    model, rom, src = load_inputs(args)
    out = output_path(args.out, args.force, default_name="model.urdf", kind="URDF", inputs=[src])
    out.write_text(to_urdf(model, rom, form=args.form, body_mass_kg=args.body_mass_kg,
                           foot_length_m=args.foot_length_mm / 1000))
    warn_defaults(args, model)
    print(f"wrote {out} (joint limits: ROM DF {rom.df:g}, PF {rom.pf:g}, INV {rom.inv:g}, EV {rom.ev:g} deg)")
    return 0
