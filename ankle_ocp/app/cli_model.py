"""``ankle-ocp export-urdf``: the patient's ankle chain as a URDF that pinocchio (or ROS) loads."""
from __future__ import annotations

import argparse

from ankle_ocp.app.cliutil import output_path
from ankle_ocp.model import PatientModel


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-urdf", help="write the identified ankle chain as a URDF",
                       description="Write the two-hinge chain (TTJ about T through b, STJ about S through c, heel frame) "
                                   "of MODEL.json as a URDF in metres.")
    p.add_argument("model", help="model JSON from identify")
    p.add_argument("--out", required=True, help="URDF file to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ankle_ocp.pinocchio_model import to_urdf  # local import: pinocchio takes ~0.15 s to load, only this command needs it
    model = PatientModel.load(args.model)
    out = output_path(args.out, args.force, default_name="model.urdf", kind="URDF", inputs=[args.model])
    out.write_text(to_urdf(model))
    print(f"wrote {out}")
    return 0
