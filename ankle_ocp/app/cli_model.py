"""``ankle-ocp export-urdf`` and ``export-osim``: the patient's ankle for robotics and biomechanics tools.

The URDF (pinocchio, ROS, roboticstoolbox, MuJoCo ...) and the OpenSim model carry the patient's
axes, hinge points, ROM as joint limits and the frame they are written in (ISB, Wu et al. 2002).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ankle_ocp.app.cliutil import file_kind, output_path, positive
from ankle_ocp.app.session_folder import FILES, folder_protocol, standard_input
from ankle_ocp.chain import ChainModel, solve_chains
from ankle_ocp.formats.opensim import clinical_motion, mot_text, to_osim
from ankle_ocp.formats.plan import read_plan
from ankle_ocp.formats.runlog import read_run_log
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
    register_osim(sub)


def load_inputs(args: argparse.Namespace) -> tuple[PatientModel, Rom, str]:
    """The model (a file, or a session folder's model.json) and the ROM (see the options' help)."""
    src, protocol = standard_input(args.model, "model"), folder_protocol(args.model, args.protocol)
    model = PatientModel.load(src)
    rom = Rom.parse(args.rom) if args.rom else Protocol.load(protocol or DEFAULT_PROTOCOL).rom
    return model, rom, str(src)


def warn_defaults(args: argparse.Namespace, model: PatientModel) -> None:
    for note in model.notes:
        print(f"ankle-ocp {args.command}: note: {note}", file=sys.stderr)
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


def register_osim(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-osim", help="write the identified ankle as an OpenSim model (+ .mot motions)",
                       description="Write MODEL.json as an OpenSim 4 model: talus and calcaneus on two PinJoints "
                                   "about the TTJ and STJ axes, a heel marker, the patient's ROM as coordinate "
                                   "ranges. Each --motion (a plan CSV or a run log) becomes a .mot of the joint "
                                   "angles over time beside --out, named after it (plan.csv -> plan.mot).")
    _common(p)
    p.add_argument("--out", required=True, help="OpenSim model to write (.osim)")
    p.add_argument("--motion", action="append", default=[], metavar="CSV",
                   help="a plan CSV or run log to write as a .mot (repeatable; default with a session folder: "
                        "its plan.csv and run_log.csv)")
    p.set_defaults(func=run_osim)


def motion_deg(model: PatientModel, path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """(t, α, β) in degrees of a plan CSV (its joint angles) or a run log (the measured gimbal
    angles solved through the model's chain, each row from neutral), and warnings."""
    if file_kind(path) == "run log":
        log = read_run_log(path)
        states, ok = solve_chains(ChainModel.from_patient(model, with_positions=False), log.psi_deg, log.theta_deg,
                                  min_conditioning=0.0)
        warnings = list(log.warnings)
        if not ok.all():
            warnings.append(f"{int((~ok).sum())} of {len(ok)} rows have no ankle pose under this model; left out")
        return log.t_s[ok], np.degrees(states[ok, 0]), np.degrees(states[ok, 1]), warnings
    plan = read_plan(path)
    return plan.t, plan.alpha_deg, plan.beta_deg, []


def run_osim(args: argparse.Namespace) -> int:
    model, rom, src = load_inputs(args)
    motions = [Path(m) for m in args.motion]
    folder = Path(args.model)
    if not motions and folder.is_dir():
        motions = [folder / FILES[k] for k in ("plan", "run_log") if (folder / FILES[k]).is_file()]
    out = output_path(args.out, args.force, default_name="model.osim", kind="OpenSim model", inputs=[src, *motions])
    mots = []
    for m in motions:
        t, a, b, warnings = motion_deg(model, m)
        mot = output_path(out.with_name(m.stem + ".mot"), args.force, kind="OpenSim motion", inputs=[src, *motions])
        mots.append((mot, mot_text(t, clinical_motion(model, a, b), name=m.name), warnings))
    out.write_text(to_osim(model, rom, body_mass_kg=args.body_mass_kg, foot_length_m=args.foot_length_mm / 1000))
    print(f"wrote {out} (coordinate ranges: ROM DF {rom.df:g}, PF {rom.pf:g}, INV {rom.inv:g}, EV {rom.ev:g} deg)")
    for mot, text, warnings in mots:
        mot.write_text(text)
        print(f"wrote {mot}")
        for w in warnings:
            print(f"ankle-ocp {args.command}: warning: {mot.name}: {w}", file=sys.stderr)
    warn_defaults(args, model)
    return 0
