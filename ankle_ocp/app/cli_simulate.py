"""``ankle-ocp simulate``: a session CSV from a hidden patient on the digital twin."""
from __future__ import annotations

import argparse

from ankle_ocp.app.cliutil import non_negative, output_path, parse_axes
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.formats.pattern import parse_pattern
from ankle_ocp.formats.session import write_session
from ankle_ocp.model import DEFAULT_POSITIONS, PatientModel
from ankle_ocp.simulate import simulate_session


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate an identification session on the digital twin",
                       description="Simulate the rig at each pose of a pattern for a patient with the given axes "
                                   "and write a session CSV (the paper's encoders unless --encoders exact).")
    p.add_argument("--axes", required=True, help="true axes theta_z,theta_y,phi_z,phi_y in degrees, e.g. 10,79,42,22")
    p.add_argument("--pattern", default="paper", help="paper | grid:AMP_DEG:N | PATTERN.csv (default paper)")
    p.add_argument("--positions", action="store_true", help="also write heel positions px_mm,py_mm,pz_mm "
                                                             "(hinge points b=(0,75,0), c=(0,45,0), P at the origin)")
    p.add_argument("--encoders", choices=("paper", "exact"), default="paper",
                   help="paper: 1440 counts/rev gimbals, 4096 platform (default); exact: no quantisation")
    p.add_argument("--noise-deg", type=non_negative, default=0.0, help="Gaussian noise on each reading (deg)")
    p.add_argument("--backlash-deg", type=non_negative, default=0.0, help="play between gimbal ring and foot (deg)")
    p.add_argument("--heel-noise-mm", type=non_negative, default=0.0, help="Gaussian noise on heel positions (mm)")
    p.add_argument("--side", choices=("right", "left"), default="right",
                   help="which foot the simulated patient puts in the rig (default right; --axes are anatomical)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated noise, for a reproducible session (default 0)")
    p.add_argument("--out", required=True, help="session CSV to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    axes = parse_axes(args.axes)
    out = output_path(args.out, args.force, default_name="session.csv", kind="session")
    pattern = parse_pattern(args.pattern)
    kw = dict(noise_deg=args.noise_deg, backlash_deg=args.backlash_deg, heel_noise_mm=args.heel_noise_mm)
    enc = EncoderModel.paper(**kw) if args.encoders == "paper" else EncoderModel(None, None, **kw)
    truth = PatientModel(*axes, side=args.side, positions=DEFAULT_POSITIONS)
    session, _ = simulate_session(truth, pattern, enc, seed=args.seed, positions=args.positions)
    write_session(session, out, comments=[
        f"simulated by ankle-ocp: axes {','.join(f'{a:g}' for a in axes)} side {args.side} pattern {args.pattern}",
        f"encoders {args.encoders} noise {args.noise_deg:g} deg backlash {args.backlash_deg:g} deg seed {args.seed}",
    ])
    print(f"wrote {session.n} samples to {out}")
    return 0
