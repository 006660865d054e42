"""``ankle-ocp run`` (execute a plan on the rig), ``ankle-ocp acquire`` (identification session) and
``ankle-ocp home`` (confirm neutral and zero the encoders: the only command that zeros).

    ankle-ocp run PLAN.csv --rig sim|emulator|SERIAL_PORT [--sim-axes TZ,TY,PZ,PY] --log LOG.csv
                  [--model MODEL.json] [--rig-config RIG.toml] [--home [--confirm]] [--force]
    ankle-ocp acquire --rig sim|emulator|SERIAL_PORT [--sim-axes ...] [--sim-rom DF,PF,INV,EV] [--pattern paper|grid:AMP:N|PATTERN.csv]
                      [--continuous [--duration-s T]] --out SESSION.csv [--rig-config RIG.toml] [--home] [--force]
    ankle-ocp home --rig sim|emulator|SERIAL_PORT [--rig-id ID] [--jog DPSI,DTHETA] [--confirm] [--forget]

Exit codes: 2 bad input or a zero the host cannot vouch for (nothing is moved), 3 the rig failed or a
watched condition stopped the run (after a soft stop), 130 Ctrl-C (after a soft stop, motors off).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from ankle_ocp.app.cliutil import (Display, add_patient_option, non_negative, parse_axes, patient_ref, positive,
                                   said_recorded)
from ankle_ocp.app.pipeline import (AcquireRequest, Controls, HomeRequest, Outcome, RigSpec, RunRequest, acquire,
                                    home, run)
from ankle_ocp.errors import BadInput
from ankle_ocp.rom import Rom
from hil.base import DEFAULT_CURRENT_LIMIT_A, FirmwareInfo
from hil.executor import RunAborted
from ankle_ocp.state import STATE_DIR_ENV
from hil.homing import JOG_MAX_DEG, JOG_SPEED_DPS, NEUTRAL_TOL_DEG, POSE_TOL_DEG
from ankle_ocp.app.pipeline.runs import MAX_TRACKING_LIMIT_DEG


def tracking_limit(value: str) -> float:
    """argparse type of --tracking-limit-deg: a number (its range is the pipeline's to check)."""
    try:
        return float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of degrees, got {value!r}") from None


def _rig_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", required=True, metavar="sim|emulator|SERIAL_PORT",
                   help="sim: in-process digital twin; emulator: the real firmware on an emulated "
                        "ATmega2560 with a simulated plant; otherwise a serial port (e.g. /dev/ttyACM0)")
    p.add_argument("--sim-axes", default=None, metavar="TZ,TY,PZ,PY",
                   help="hidden patient axes theta_z,theta_y,phi_z,phi_y (deg) for sim/emulator "
                        "(default 10,79,42,22): the anatomical axes of the --side foot (a left foot is mirrored "
                        "into the rig)")
    p.add_argument("--backlash-deg", type=non_negative, default=0.0,
                   help="sim/emulator: backlash of the worm gears (deg, default 0)")
    p.add_argument("--sim-fast", action="store_true",
                   help="sim only: run the twin on simulated time, as fast as the computer allows")
    p.add_argument("--sim-platform-lag-ms", type=non_negative, default=0.0, metavar="MS",
                   help="sim only: the platform yaw encoder reads the platform this late (foot/platform "
                        "compliance; default 0)")
    p.add_argument("--sim-seed", type=int, default=None, metavar="N",
                   help="sim only: the twin's unit-to-unit spread (its worm gears' friction drawn from this seed; "
                        "default: the nominal twin)")
    p.add_argument("--sim-rom", default=None, metavar="DF,PF,INV,EV",
                   help="sim/emulator: the hidden foot's range of motion (deg); beyond it the simulated foot resists "
                        "steeply until the motors stall (default: no ROM modelled)")
    p.add_argument("--state-dir", metavar="DIR", default=None,
                   help=f"where the host keeps each rig's confirmed zero and last pose (default ${STATE_DIR_ENV}, "
                        "else $XDG_STATE_HOME/ankle-ocp, else ~/.local/state/ankle-ocp)")
    p.add_argument("--confirm", action="store_true",
                   help="the operator confirms on the command line that the foot is strapped at neutral "
                        "(default: asked at the terminal)")


def add_current_limit_option(p: argparse.ArgumentParser) -> None:
    """--current-limit-a: each motor's current limit while this command drives the rig."""
    p.add_argument("--current-limit-a", type=float, default=None, metavar="A",
                   help=f"each motor's current limit this session (A, default {DEFAULT_CURRENT_LIMIT_A:g}; at most the "
                        f"firmware's ceiling {FirmwareInfo(0, '').current_ceiling_a:g}): a motor held at it is backed "
                        "off by the firmware and the motion stops")


def _common(p: argparse.ArgumentParser) -> None:
    _rig_options(p)
    p.add_argument("--rig-config", metavar="RIG.toml", default=None,
                   help="gimbal limits (default: built-in limits, docs/formats.md#rig-toml)")
    p.add_argument("--home", action="store_true",
                   help="home first, in this connection (the procedure of 'ankle-ocp home', without --jog): "
                        "needed where every connection is a fresh board (--rig sim or emulator, a Mega2560 "
                        "that resets when the port opens)")
    add_current_limit_option(p)
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")


HOME_HELP = f"""\
Make the rig's encoder zero one the host can vouch for. The encoders count from wherever the rig stood
at ZERO, and a reset of the board (port opened with DTR, brown-out, power return) restarts them there;
the worm gears hold the pose meanwhile. 'run' and 'acquire' never zero: they refuse (exit 2) unless the
host's record of this rig (--state-dir, one file per --rig-id) says the counts are still those of the
last confirmed zero.

Procedure, with the foot strapped:
  1. 'ankle-ocp home --rig PORT' shows the reading and what the host knows: the pose it saw last, and
     whether the board was reset or used by another program since.
  2. If the host can tell where the rig stands (the frame of the last confirmed zero, or the last pose
     it saw before a reset), that pose must be neutral: psi, theta within +-{NEUTRAL_TOL_DEG[0]:g} deg and the platform
     phi within +-{NEUTRAL_TOL_DEG[2]:g} deg. Otherwise nothing is zeroed and the command says which --jog DPSI,DTHETA
     brings it back (at most {JOG_MAX_DEG:g} deg per call, {JOG_SPEED_DPS:g} deg/s, motors off afterwards); --forget drops the
     host's last pose (the zero then rests on the operator alone).
  3. The operator checks neutral by eye: sole flat on the platform, shank perpendicular to it, foot
     pointing straight ahead; and types 'neutral' at the prompt (or gives --confirm).
  4. ZERO is sent inside the firmware's homing state (HOME_BEGIN ... HOME_END, motors off, a latched
     fault cleared there), the reading checked to be 0 with the firmware's "zeroed since reset" flag
     set, and the confirmed zero recorded with the firmware's session number and uptime.
Every later run/acquire checks at connect: no reset (session counter and uptime only go up, the
zeroed flag still set), no session of another program in between, and the reading equal to the pose
stored at the end of the previous run/acquire/home (psi, theta within {POSE_TOL_DEG[0]:g} deg, phi {POSE_TOL_DEG[2]:g} deg).
"""


def register(sub: argparse._SubParsersAction) -> None:
    for reg in (register_home, register_run, register_acquire):
        reg(sub)


def register_home(sub: argparse._SubParsersAction) -> None:
    h = sub.add_parser("home", help="confirm neutral with the foot strapped and zero the rig's encoders there",
                       description=HOME_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    h.add_argument("--rig-id", default=None, help="id of this rig (default: sim, emulator or serial:PORT); "
                                                  "the host keeps one record per id")
    h.add_argument("--jog", default=None, metavar="DPSI,DTHETA",
                   help=f"first move the gimbals by this much (deg, each at most {JOG_MAX_DEG:g}) at "
                        f"{JOG_SPEED_DPS:g} deg/s, e.g. back to neutral as the last refusal said")
    h.add_argument("--forget", action="store_true",
                   help="drop the host's last pose of this rig (e.g. it was moved with the power off): only the "
                        "operator's confirmation then vouches for neutral")
    _rig_options(h)
    h.set_defaults(func=home_cmd)


def register_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="execute a plan on the rig (sim, emulator or serial port) and log it",
                       description="Move jerk-limited to the plan's start, stream the plan at the control rate "
                                   "and log every period; soft stop on faults, tracking error, lost link or "
                                   "Ctrl-C. Prints RMS/peak tracking error and the off-axis error of the "
                                   "measured motion.")
    p.add_argument("plan", metavar="PLAN.csv", help="plan written by 'ankle-ocp plan', or a session folder")
    p.add_argument("--log", metavar="LOG.csv", help="run log CSV to write (default with a session folder: its "
                                                      "run_log.csv)")
    p.add_argument("--model", metavar="MODEL.json", default=None,
                   help="patient model for the off-axis report (default: the model recorded in "
                        "PLAN.summary.json, if it can be found)")
    p.add_argument("--side", choices=("right", "left"), default=None,
                   help="the foot now in the rig: warns when the model was identified for the other one "
                        "(sim/emulator: the simulated foot, default the model's)")
    p.add_argument("--rig-id", default=None, help="id of this rig: warns when the model was identified on another")
    p.add_argument("--tracking-limit-deg", type=tracking_limit, default=3.0,
                   help=f"stop when the tracking error exceeds this (deg, default 3, at most {MAX_TRACKING_LIMIT_DEG:g})")
    _common(p)
    add_patient_option(p, "the run's log (the plan refused, before the rig opens, unless the record allows it: "
                          "this patient's plan, for the patient's latest model or the one named with --model, "
                          "inside the patient's current ROM in the record, the ROM the run is then guarded with)")
    p.set_defaults(func=run_cmd)


def register_acquire(sub: argparse._SubParsersAction) -> None:
    a = sub.add_parser("acquire", help="record an identification session on the rig",
                       description="Drive the identification pattern stop-and-go (jerk-limited moves), record "
                                   "the settled encoder readings and write a session CSV for 'identify'; or, "
                                   "with --continuous, sweep through the poses without stopping and record "
                                   "every telemetry row.")
    a.add_argument("--pattern", default="paper", help="paper | grid:AMP_DEG:N | PATTERN.csv (default paper)")
    a.add_argument("--out", required=True, metavar="SESSION.csv", help="session CSV to write")
    a.add_argument("--rig-id", default=None, help="id of this rig stored in the session (default: sim, "
                                                   "emulator or serial:PORT)")
    a.add_argument("--continuous", action="store_true",
                   help="sweep jerk-limited through the poses without stopping and record every telemetry row "
                        "(100 Hz, with its telemetry time t_s); identify then estimates the platform encoder's lag")
    a.add_argument("--duration-s", type=positive, default=None, metavar="T",
                   help="--continuous: sweep forward, back, forward ... through the poses as far as fits T s "
                        "(default: once through)")
    a.add_argument("--settle-ms", type=positive, default=None,
                   help="stop-and-go: encoders must be steady this long before a sample is taken (default 150 ms)")
    a.add_argument("--rom", default=None, metavar="DF,PF,INV,EV",
                   help=f"the patient's range of motion (deg, default {Rom().text()}): the path and every setpoint "
                        "and measured pose are kept inside it for every plausible pair of axes (the population "
                        "envelope), or about the axes of --model")
    a.add_argument("--model", default=None, metavar="MODEL.json",
                   help="a model of this patient from an earlier session: the envelope is then the ROM about its "
                        "axes, the measured poses with a margin for its uncertainty, instead of the population's")
    a.add_argument("--no-envelope", action="store_true",
                   help="only with no patient on the rig (a bench test, a phantom foot): no joint-space envelope; "
                        "the rig range and the firmware's limits still apply, and the session says so")
    a.add_argument("--side", choices=("right", "left"), default="right", help="the foot in the rig (default right)")
    a.add_argument("--approach", choices=("outward", "direct"), default=None,
                   help="outward (default): every gimbal enters its final count the same way (from a pre-pose "
                        "six counts nearer neutral), so identify can model where it rests; direct: move straight "
                        "to each pose (faster, but the rest error then follows the pose order: biased axes)")
    _common(a)
    a.set_defaults(func=acquire_cmd)


# --------------------------------------------------------------------------------------------
def rig_spec(args: argparse.Namespace, home_first=None) -> RigSpec:
    """The rig options as a rig specification (``home_first``: the operator's confirmation when the
    rig is homed in the command's own connection)."""
    return RigSpec(args.rig, parse_axes(args.sim_axes, "--sim-axes") if args.sim_axes is not None else None,
                   getattr(args, "side", None), args.backlash_deg, args.sim_fast, args.sim_platform_lag_ms,
                   Rom.parse(args.sim_rom, "--sim-rom") if args.sim_rom is not None else None, args.sim_seed,
                   getattr(args, "rig_config", None), args.state_dir, getattr(args, "rig_id", None), home_first)


def run_cmd(args: argparse.Namespace) -> int:
    spec = rig_spec(args, _home_first(args))
    req = RunRequest(args.plan, spec, args.log, args.model, args.tracking_limit_deg, args.current_limit_a, args.force,
                     patient=patient_ref(args))
    with Display("run") as shown:
        res = run(replace(req, controls=Controls(**shown.callbacks())))
    rc = said_recorded("run", res.recorded)
    if res.refine_error:
        print(f"ankle-ocp run: warning: {res.refine_error}", file=sys.stderr)
    if res.refinement is not None:
        ref = res.refinement.refinement
        for w in res.refinement.warnings:
            print(f"ankle-ocp run: {w}", file=sys.stderr)
        m = res.refinement.model
        print(f"run: refined model {res.refinement.path}: {ref.verdict.value} (95 % cones TTJ {m.ttj_ci95_deg:.3f}, "
              f"STJ {m.stj_ci95_deg:.3f} deg); " + ("the patient's next model" if ref.accepted else
                                                   "kept and flagged, not used: the model stays the one this run used"))
        rc = max(rc, said_recorded("run", res.refined))
    if res.outcome is not Outcome.COMPLETED:
        raise RunAborted(res.message, res.report)
    return rc


def acquire_cmd(args: argparse.Namespace) -> int:
    spec = rig_spec(args, _home_first(args))
    req = AcquireRequest(spec, args.out, args.pattern, Rom.parse(args.rom, "--rom") if args.rom is not None else None,
                         args.model, not args.no_envelope, args.continuous, args.duration_s, args.settle_ms,
                         args.approach, current_limit_a=args.current_limit_a, force=args.force)
    with Display("acquire") as shown:
        res = acquire(replace(req, controls=Controls(**shown.callbacks())))
    if res.outcome is not Outcome.COMPLETED:
        raise RunAborted(res.message)
    return 0


def _home_first(args: argparse.Namespace):
    """run/acquire --home: the operator's confirmation for homing first; None without --home."""
    if args.home:
        return confirmer(args)
    if args.confirm:
        raise BadInput("confirms neutral for homing: give it with --home (or to 'ankle-ocp home')", where="--confirm")
    return None


def confirmer(args: argparse.Namespace):
    """The operator's confirmation of neutral: --confirm, else a typed answer at the terminal."""
    if args.confirm:
        def given(text: str) -> bool:
            print(f"{text} -- confirmed by --confirm")
            return True
        return given
    if not sys.stdin.isatty():
        raise BadInput("no terminal to confirm neutral at: check the foot, then give --confirm", where="--confirm")

    def ask(text: str) -> bool:
        print(text)
        try:
            return input("Type 'neutral' to zero here (anything else stops): ").strip().lower() == "neutral"
        except EOFError:
            return False
    return ask


def home_cmd(args: argparse.Namespace) -> int:
    spec = rig_spec(args)
    jog = None
    if args.jog is not None:
        try:
            jog = tuple(float(x) for x in args.jog.split(","))
        except ValueError:
            raise BadInput(f"expected DPSI,DTHETA in degrees, got {args.jog!r}", where="--jog") from None
    spec.check()
    home(HomeRequest(spec, confirmer(args), jog, args.forget, Controls(echo=print)))
    if spec.simulated:
        print(f"note: each --rig {args.rig} is a new simulated board; to run on a homed one use run/acquire --home")
    return 0
