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
import json
import math
import sys
from pathlib import Path

import numpy as np

from ankle_ocp.app.cliutil import Progress, check_port, non_negative, output_path, parse_axes, positive
from ankle_ocp.app.session_folder import default_output, standard_input
from ankle_ocp.envelope import Envelope, ModelEnvelope, PopulationEnvelope
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.pattern import parse_pattern
from ankle_ocp.formats.plan import Plan, read_plan, samples_hash, summary_path
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel, check_compatibility, check_physical, model_hash
from ankle_ocp.rom import Rom
from ankle_ocp.consistency import ModelConsistency
from hil import rig as rigs
from hil.base import DEFAULT_CURRENT_LIMIT_A, FirmwareInfo
from hil.acquire import DEFAULT_APPROACH, DEFAULT_SETTLE_MS, acquire, check_pattern
from hil.continuous import acquire_continuous, fill_sweep
from hil.executor import run_plan
from hil.homing import (JOG_MAX_DEG, JOG_SPEED_DPS, NEUTRAL_TOL_DEG, POSE_TOL_DEG, STATE_DIR_ENV, ZeroStore, home,
                        zero_checked)
from identification.path_safety import tour_path
from identification.sequential import SD_INFLATION, estimate_population, prior_from_model
from trajectories.paths import GimbalMap

#: a larger tracking limit would switch the check off in effect (the servo is far off its command)
MAX_TRACKING_LIMIT_DEG = 10.0


def tracking_limit(value: str) -> float:
    """argparse type of --tracking-limit-deg: 0 < limit <= MAX_TRACKING_LIMIT_DEG."""
    v = positive(value)
    if v > MAX_TRACKING_LIMIT_DEG:
        raise argparse.ArgumentTypeError(f"{v:g} deg would switch the tracking check off; expected at most "
                                         f"{MAX_TRACKING_LIMIT_DEG:g} deg")
    return v


def current_limit(value: str) -> float:
    """argparse type of --current-limit-a: a positive number of amperes, at most the compiled ceiling."""
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a current in amperes, got {value!r}") from None
    ceiling = FirmwareInfo(0, "").current_ceiling_a
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive current in amperes, got {value!r}")
    if v > ceiling:
        raise argparse.ArgumentTypeError(f"{v:g} A is above the firmware's ceiling of {ceiling:g} A "
                                         "(CURRENT_CEILING_MA in hil/firmware/ankle_rig/config.h)")
    return v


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
    p.add_argument("--sim-rom", default=None, metavar="DF,PF,INV,EV",
                   help="sim/emulator: the hidden foot's range of motion (deg); beyond it the simulated foot resists "
                        "steeply until the motors stall (default: no ROM modelled)")
    p.add_argument("--state-dir", metavar="DIR", default=None,
                   help=f"where the host keeps each rig's confirmed zero and last pose (default ${STATE_DIR_ENV}, "
                        "else $XDG_STATE_HOME/ankle-ocp, else ~/.local/state/ankle-ocp)")
    p.add_argument("--confirm", action="store_true",
                   help="the operator confirms on the command line that the foot is strapped at neutral "
                        "(default: asked at the terminal)")


def _common(p: argparse.ArgumentParser) -> None:
    _rig_options(p)
    p.add_argument("--rig-config", metavar="RIG.toml", default=None,
                   help="gimbal limits (default: built-in limits, interfaces.md)")
    p.add_argument("--home", action="store_true",
                   help="home first, in this connection (the procedure of 'ankle-ocp home', without --jog): "
                        "needed where every connection is a fresh board (--rig sim or emulator, a Mega2560 "
                        "that resets when the port opens)")
    p.add_argument("--current-limit-a", type=current_limit, default=None, metavar="A",
                   help=f"each motor's current limit this session (A, default {DEFAULT_CURRENT_LIMIT_A:g}; at most the "
                        f"firmware's ceiling {FirmwareInfo(0, '').current_ceiling_a:g}): a motor held at it is backed "
                        "off by the firmware and the motion stops")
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
                   help="the foot now in the rig: warns when the model was identified for the other one")
    p.add_argument("--rig-id", default=None, help="id of this rig: warns when the model was identified on another")
    p.add_argument("--tracking-limit-deg", type=tracking_limit, default=3.0,
                   help=f"stop when the tracking error exceeds this (deg, default 3, at most {MAX_TRACKING_LIMIT_DEG:g})")
    _common(p)
    p.set_defaults(func=run_cmd)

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
def _rig_kwargs(args: argparse.Namespace) -> tuple[tuple | None, dict]:
    axes = parse_axes(args.sim_axes, "--sim-axes") if args.sim_axes is not None else None
    kw: dict = {}
    if args.rig in rigs.SIM_SPECS:
        kw["backlash_deg"] = args.backlash_deg
        if getattr(args, "side", None) is not None:   # --sim-axes are then that foot's anatomical axes
            kw["side"] = args.side
        if args.sim_rom is not None:
            kw["foot_rom"] = Rom.parse(args.sim_rom, "--sim-rom")
        if args.rig == "sim":
            kw["realtime"] = not args.sim_fast
            if args.sim_platform_lag_ms > 0:
                kw["platform_lag_s"] = args.sim_platform_lag_ms / 1000.0
        elif args.sim_fast:
            raise BadInput("--sim-fast applies to --rig sim only (the emulator runs in real time)", where="--sim-fast")
        elif args.sim_platform_lag_ms > 0:
            raise BadInput("--sim-platform-lag-ms applies to --rig sim only (the emulator's firmware latches all "
                           "three encoders together)", where="--sim-platform-lag-ms")
    else:
        if not args.rig.strip():
            raise BadInput("expected sim, emulator or a serial port", where="--rig")
        for opt, given in (("--sim-axes", axes is not None), ("--backlash-deg", args.backlash_deg > 0),
                           ("--sim-fast", args.sim_fast), ("--sim-platform-lag-ms", args.sim_platform_lag_ms > 0),
                           ("--sim-rom", args.sim_rom is not None)):
            if given:
                raise BadInput(f"{opt} applies to --rig sim or emulator only, not to a serial port", where=opt)
        check_port(args.rig)
    return axes, kw


def _find_model(plan_path: Path, explicit: str | None):
    if explicit is not None:
        return PatientModel.load(explicit), explicit
    sp = summary_path(plan_path)
    if not sp.exists():
        return None, None
    try:
        recorded = json.loads(sp.read_text()).get("model")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return None, None
    if not recorded:
        return None, None
    for cand in (Path(recorded), plan_path.parent / recorded, plan_path.parent / Path(recorded).name):
        if cand.is_file():
            try:
                return PatientModel.load(cand), str(cand)
            except BadInput:
                return None, None
    return None, None


#: how far (deg) the CSV's alpha/beta may be from the joint angles its psi/theta imply, and
#: beyond the summary's ROM: the CSV's 9 decimals are far finer; an edit of 0.05 deg is not a plan
JOINT_TOL_DEG = 0.05
SUMMARY_KEYS = ("plan_samples_hash", "model_hash", "limits", "rom_deg")


def _read_summary(plan_path: Path) -> dict:
    sp = summary_path(plan_path)
    if not sp.is_file():
        raise BadInput(f"the plan has no summary {sp.name} (written by 'ankle-ocp plan' beside it): "
                       "cannot tell which model, ROM and rig it was planned for", file=str(plan_path))
    try:
        s = json.loads(sp.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BadInput(f"not the planner's summary JSON ({exc.__class__.__name__})", file=str(sp)) from None
    if not isinstance(s, dict):
        raise BadInput("expected a JSON object (the planner's summary)", file=str(sp))
    missing = [k for k in SUMMARY_KEYS if k not in s]
    if missing:
        raise BadInput(f"the summary lacks {', '.join(missing)} (made by an older planner?): re-plan", file=str(sp))
    return s


def check_binding(plan_path: Path, plan: Plan, summary: dict, limits: RigLimits, model: PatientModel | None,
                  model_src: str | None, rig_src: str) -> None:
    """Refuse (BadInput, one line) a plan that is not the one planned for this model, ROM and rig."""
    sp = str(summary_path(plan_path))
    if samples_hash(plan) != summary["plan_samples_hash"]:
        raise BadInput(f"the plan's samples do not match plan_samples_hash of {Path(sp).name} "
                       "(the CSV was edited after planning): re-plan", file=str(plan_path))
    if summary["limits"] != limits.to_dict():
        diff = sorted(k for k in set(summary["limits"]) | set(limits.to_dict())
                      if summary["limits"].get(k) != limits.to_dict().get(k))
        raise BadInput(f"planned for other rig limits than {rig_src} ({', '.join(diff)} differ): re-plan for this rig",
                       file=sp, where="field limits")
    rom = summary["rom_deg"]
    try:
        df, pf, inv, ev = (float(rom[k]) for k in ("df", "pf", "inv", "ev"))
    except (KeyError, TypeError, ValueError):
        raise BadInput(f"expected df, pf, inv, ev in degrees, got {rom!r}", file=sp, where="field rom_deg") from None
    a, b = plan.alpha_deg, plan.beta_deg
    if model is None:
        s_df = s_inv = None
        lim_a, lim_b = max(df, pf), max(inv, ev)            # signs unknown: the wider side of each
        k = int(np.argmax(np.maximum(np.abs(a) - lim_a, np.abs(b) - lim_b)))
        if abs(a[k]) > lim_a + JOINT_TOL_DEG or abs(b[k]) > lim_b + JOINT_TOL_DEG:
            raise BadInput(f"joint angles alpha {a[k]:.2f}, beta {b[k]:.2f} deg at t = {plan.t[k]:.2f} s leave the "
                           f"summary's ROM {rom}", file=str(plan_path))
        return
    if summary["model_hash"] != model_hash(model):
        raise BadInput(f"planned for another model than {model_src} (model_hash {summary['model_hash'][:19]}... "
                       f"in {Path(sp).name}, {model_hash(model)[:19]}... here): plan for this patient",
                       file=str(plan_path))
    implied = GimbalMap(model).gimbal(plan.joint)[:, :2]
    err = np.abs(implied - plan.gimbal[:, :2])
    k, i = np.unravel_index(int(np.argmax(err)), err.shape)
    if err[k, i] > JOINT_TOL_DEG:
        name = ("psi_deg", "theta_deg")[i]
        raise BadInput(f"alpha_deg/beta_deg ({a[k]:.3f}, {b[k]:.3f}) disagree with {name} under {model_src}: "
                       f"{plan.gimbal[k, i]:.3f} deg in the CSV, {implied[k, i]:.3f} deg implied "
                       f"(tolerance {JOINT_TOL_DEG:g} deg)", file=str(plan_path), where=f"t = {plan.t[k]:.3f} s")
    s_df, s_inv = model.clinical_signs()
    clin_a, clin_b = s_df * a, s_inv * b
    over = np.column_stack([clin_a - df, -clin_a - pf, clin_b - inv, -clin_b - ev])
    k, i = np.unravel_index(int(np.argmax(over)), over.shape)
    if over[k, i] > JOINT_TOL_DEG:
        word, lim = (("DF", df), ("PF", pf), ("INV", inv), ("EV", ev))[i]
        raise BadInput(f"the joint angles reach {word} {lim + over[k, i]:.2f} deg at t = {plan.t[k]:.2f} s, beyond the "
                       f"summary's ROM {word} {lim:g} deg", file=str(plan_path))


def check_envelope(envelope: Envelope, psi, theta, t, source: str, what: str = "t", hint: str = "") -> None:
    """Refuse (BadInput, one line, nothing moved) a path whose setpoints leave the envelope: the
    same check the streaming loop makes, once, on every sample up front."""
    ex = envelope.setpoints(psi, theta)
    if ex.breached:
        raise BadInput(ex.line(f"at {what} = {t[ex.index]:.2f} s") + "; nothing was moved" + hint, file=source)


ACQUIRE_HINT = ("; a pattern designed for this ROM keeps every plausible patient inside it (ankle-ocp session, or "
                "ankle-ocp design --rom DF,PF,INV,EV), or give the ROM measured on this patient (--rom) or a model of "
                "this patient (--model)")


def _acquire_envelope(args: argparse.Namespace) -> Envelope | None:
    """acquire's envelope: always one unless --no-envelope (no patient on the rig) says otherwise:
    with --model the patients its estimate allows (as the second design stage: each of them inside
    the ROM), about its axes if it has no covariance, else the population's; --rom or the
    project's default ROM."""
    if args.no_envelope:
        if args.rom is not None or args.model is not None:
            raise BadInput("--no-envelope is for a rig with no patient; it cannot be combined with --rom or --model",
                           where="--no-envelope")
        print("ankle-ocp acquire: --no-envelope: no joint-space envelope guards this motion (only the rig range "
              "and the firmware's limits); never use it with a patient's foot in the rig")
        return None
    rom = Rom.parse(args.rom, "--rom") if args.rom is not None else Rom()
    if args.model is None:
        return PopulationEnvelope(rom, args.side)
    model = check_physical(PatientModel.load(args.model), args.model, exercise=False)
    if model.side != args.side:
        raise BadInput(f"the model is of a {model.side} foot, --side is {args.side}", file=args.model)
    if model.extra.get("covariance_axes_deg2") is None:     # cones only: the ROM about its axes, cones as margin
        return ModelEnvelope(model, rom)
    # the patients the model's estimate allows: the points the second design keeps inside the ROM
    allowed = estimate_population(prior_from_model(model))
    return PopulationEnvelope(rom, args.side, mean_deg=allowed.mean_deg, sd_deg=allowed.sd_deg,
                              prior=f"the estimate of {Path(args.model).name} times the anatomy prior (the estimate's "
                                    f"sd x{SD_INFLATION:g}: the patients 'design --model' keeps inside the ROM)")


def _run_envelope(model: PatientModel | None, summary: dict, side: str | None) -> Envelope:
    """The run's envelope: about the model's axes, or the population's when no model is known."""
    rom = Rom(*(float(summary["rom_deg"][k]) for k in ("df", "pf", "inv", "ev")))
    if model is not None:
        return ModelEnvelope(model, rom)
    return PopulationEnvelope(rom, side or "right")


def run_cmd(args: argparse.Namespace) -> int:
    axes, kw = _rig_kwargs(args)
    limits = RigLimits.load(args.rig_config)
    given = args.plan
    args.plan = str(standard_input(given, "plan"))
    args.log = default_output(args.log, [given], "--log")
    plan_path = Path(args.plan)
    plan = read_plan(plan_path, limits)
    log_path = output_path(args.log, args.force, "--log", default_name="run_log.csv", kind="run log",
                           inputs=[args.plan] + ([args.model] if args.model else []))
    if log_path.resolve() == plan_path.resolve():
        raise BadInput("the log would overwrite the plan", file=str(log_path), where="--log")
    summary = _read_summary(plan_path)
    model, model_src = _find_model(plan_path, args.model)
    if model is not None:
        check_physical(model, model_src)
    else:
        print("ankle-ocp run: warning: no model given or found (--model): the plan is not checked against "
              "the patient's model, only its samples hash, rig limits and ROM; at run time the population envelope "
              "guards the joints", file=sys.stderr)
    check_binding(plan_path, plan, summary, limits, model, model_src, args.rig_config or "the built-in limits")
    if model is not None:
        for warning in check_compatibility(model, side=args.side, rig_id=args.rig_id):
            print(f"ankle-ocp run: warning: {warning}", file=sys.stderr)
    envelope = _run_envelope(model, summary, args.side)
    check_envelope(envelope, plan.psi_deg, plan.theta_deg, plan.t, str(plan_path), "plan t")
    if args.rig in rigs.SIM_SPECS and args.side is None and model is not None:
        kw["side"] = model.side            # the simulated foot is the plan's model's foot unless --side says
    consistency = ModelConsistency(model, Path(model_src).name) if model is not None else None
    comments = [f"model {model_src}" if model_src else "model: none (no off-axis report)"]
    if args.rig in rigs.SIM_SPECS:
        comments.append(f"sim_axes {args.sim_axes or 'default'}; backlash {args.backlash_deg:g} deg"
                        + (f"; foot ROM {args.sim_rom} deg (DF,PF,INV,EV)" if args.sim_rom else ""))
    confirm = _home_first(args)
    rig = rigs.open_rig(args.rig, axes, **kw)
    with zero_checked(rig, ZeroStore(args.state_dir), _rig_id(args), "run", **_homing(args, confirm)), \
            Progress("run", plan.duration, enabled=plan.duration > 1.0) as bar:
        run_plan(rig, plan, limits, log_path, model=model, envelope=envelope, consistency=consistency,
                 tracking_limit_deg=args.tracking_limit_deg, current_limit_a=args.current_limit_a,
                 zero=False, comments=comments, progress=lambda d, t: bar.update(d),
                 echo=bar.echo, plan_source=str(plan_path))
    if model is None:
        print("no model given or recorded in the plan summary: off-axis report skipped (use --model)")
    return 0


def acquire_cmd(args: argparse.Namespace) -> int:
    if args.continuous:
        for opt, given in (("--settle-ms", args.settle_ms is not None), ("--approach", args.approach is not None)):
            if given:
                raise BadInput(f"{opt} applies to stop-and-go only, not to --continuous", where=opt)
    elif args.duration_s is not None:
        raise BadInput("applies to --continuous only (a stop-and-go pattern for a time budget: "
                       "ankle-ocp design --duration-s)", where="--duration-s")
    axes, kw = _rig_kwargs(args)
    limits = RigLimits.load(args.rig_config)
    pattern = check_pattern(parse_pattern(args.pattern), limits)
    poses = pattern
    if args.continuous and args.duration_s is not None:
        poses = fill_sweep(pattern, limits, args.duration_s)   # refuse a budget too short before anything moves
    envelope = _acquire_envelope(args)
    if envelope is not None:    # the route acquire streams (via the pre-poses when outward), every control period
        route = "outward" if not args.continuous and (args.approach or DEFAULT_APPROACH) == "outward" else "sweep"
        path = tour_path(poses, limits, every=1, approach=route)
        t = np.arange(len(path)) * limits.dt
        check_envelope(envelope, path[:, 0], path[:, 1], t, f"--pattern {args.pattern}",
                       f"t (the {'route via the pre-poses' if route == 'outward' else 'path through the poses'})",
                       hint=ACQUIRE_HINT)
    out = output_path(args.out, args.force, default_name="session.csv", kind="session",
                      inputs=[args.pattern] if args.pattern.lower().endswith(".csv") else [])
    comments = []
    if args.rig in rigs.SIM_SPECS:
        comments.append(f"sim_axes: {args.sim_axes or 'default'}; backlash {args.backlash_deg:g} deg"
                        + (f"; platform lag {args.sim_platform_lag_ms:g} ms" if args.sim_platform_lag_ms else "")
                        + (f"; foot ROM {args.sim_rom} deg (DF,PF,INV,EV)" if args.sim_rom else ""))
    confirm = _home_first(args)
    rig = rigs.open_rig(args.rig, axes, **kw)
    with zero_checked(rig, ZeroStore(args.state_dir), _rig_id(args), "acquire", **_homing(args, confirm)):
        if args.continuous:
            with Progress("acquire", 1.0) as bar:
                acquire_continuous(rig, pattern, out, limits=limits, duration_s=args.duration_s, zero=False,
                                   envelope=envelope, current_limit_a=args.current_limit_a,
                                   rig_id=args.rig_id, comments=comments, pattern_name=args.pattern,
                                   progress=lambda d, t: bar.update(d / t if t > 0 else 1.0), echo=bar.echo)
            return 0
        with Progress("acquire", len(pattern)) as bar:
            acquire(rig, pattern, out, limits=limits, settle_ms=args.settle_ms or DEFAULT_SETTLE_MS,
                    zero=False, rig_id=args.rig_id, comments=comments, pattern_name=args.pattern,
                    approach=args.approach or DEFAULT_APPROACH, envelope=envelope,
                    current_limit_a=args.current_limit_a, progress=lambda i, n: bar.update(i), echo=bar.echo)
    return 0


def _rig_id(args: argparse.Namespace) -> str:
    """--rig-id, else what hil.acquire.default_rig_id gives once connected: sim, emulator or serial:PORT."""
    if args.rig_id:
        return args.rig_id
    return args.rig if args.rig in rigs.SIM_SPECS else f"serial:{args.rig}"


def _homing(args: argparse.Namespace, confirm) -> dict:
    """zero_checked's homing options. Every --rig sim|emulator is a new simulated board made at its
    true neutral: it has no past pose (forget) and is homed in the same connection (--home)."""
    if args.rig in rigs.SIM_SPECS:
        return {"home_first": confirm, "forget": True,
                "hint": f"add --home (each --rig {args.rig} is a new simulated board, homed in its own connection)"}
    return {"home_first": confirm, "hint": f"run `ankle-ocp home --rig {args.rig}` first",
            "home_hint": f"ankle-ocp home --rig {args.rig}"}


def _home_first(args: argparse.Namespace):
    """run/acquire --home: the operator's confirmation for homing first; None without --home."""
    if args.home:
        return _confirmer(args)
    if args.confirm:
        raise BadInput("confirms neutral for homing: give it with --home (or to 'ankle-ocp home')", where="--confirm")
    return None


def _confirmer(args: argparse.Namespace):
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
    axes, kw = _rig_kwargs(args)
    jog = None
    if args.jog is not None:
        try:
            jog = tuple(float(x) for x in args.jog.split(","))
        except ValueError:
            raise BadInput(f"expected DPSI,DTHETA in degrees, got {args.jog!r}", where="--jog") from None
    confirm = _confirmer(args)
    rig = rigs.open_rig(args.rig, axes, **kw)
    try:
        home(rig, ZeroStore(args.state_dir), _rig_id(args), confirm, jog=jog, forget=args.forget,
             hint=f"ankle-ocp home --rig {args.rig}")
    finally:
        rig.close()
    if args.rig in rigs.SIM_SPECS:
        print(f"note: each --rig {args.rig} is a new simulated board; to run on a homed one use run/acquire --home")
    return 0
