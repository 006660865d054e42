"""``ankle-ocp session``: the designed acquisition in one step (as many stages as pay, or
``--two-stage``), into one session folder.

    ankle-ocp session --rig sim|emulator|SERIAL_PORT --out DIR [--rom DF,PF,INV,EV] [--duration-s T]
                      [--first-s T1] [--side right|left] [--resume] [--force] ...

The options become a :class:`~ankle_ocp.app.pipeline.SessionRequest`; the pipeline's session runs
its stages (design, acquire, identify, then a decision and design, acquire, identify per later
stage; ``--two-stage``: six), each the pipeline's own stage, and this command
prints each stage's result as that stage's command would. A stop keeps every file written and names
the stage and the command that continues (``--resume``, or first the stage to redo by hand).
"""
from __future__ import annotations

import argparse
import shlex
from dataclasses import replace

from ankle_ocp.app import cli_design, cli_identify
from ankle_ocp.app.cli_rig import add_current_limit_option, confirmer
from ankle_ocp.app.cliutil import Display, add_patient_option, non_negative, parse_axes, patient_ref, said_recorded
from ankle_ocp.app.pipeline import (Controls, DesignRequest, DesignResult, IdentifyResult, RigSpec, SessionRequest,
                                    session)
from ankle_ocp.app.pipeline.designs import NextStageRequest, NextStageResult
from ankle_ocp.errors import AnkleOcpError, BadInput
from identification.stages import StopReason
from ankle_ocp.rom import DEFAULT_ROM, Rom

S = SessionRequest(out=".", rig=RigSpec())


class StageStopped(AnkleOcpError):
    """A stage stopped the session; carries that stage's exit code (2 bad input, 3 stopped or refused, 130 Ctrl-C)."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "session", help="the designed identification in one step: design, acquire, identify, while it pays, into DIR",
        description="The designed acquisition in one command: a first pattern safe for 99.9 %% of the population "
                    "prior, its acquisition and model; then, while it pays, a next stage designed for the patients "
                    "the estimate so far allows (stop-and-go while a cone is wide, a continuous sweep when it "
                    "carries more), its acquisition and the fit of every session so far, until both 95 %% cones "
                    "are within --target-cone-deg or the budget is spent (the command says which); the joint fit "
                    "into model.json. All files in the session folder DIR (pattern_first.csv, session_first.csv, "
                    "model_first.json, pattern_second.csv, session_second.csv, model_2.json, pattern_3.csv ...). "
                    "--two-stage: one second pattern for the first model, its acquisition and the joint fit. "
                    "A command of its own rather than "
                    "'acquire --design': acquire records one session from one pattern into one CSV, this designs "
                    "and identifies too and fills a folder. A stop (rig fault, refused fit, Ctrl-C) keeps every "
                    "file and prints the command that continues (--resume).")
    p.add_argument("--out", required=True, metavar="DIR", help="session folder to write")
    p.add_argument("--rom", default=DEFAULT_ROM.text(),
                   help=f"patient range of motion DF,PF,INV,EV in degrees (default {DEFAULT_ROM.text()})")
    p.add_argument("--duration-s", type=_float, default=S.duration_s,
                   help=f"acquisition time budget of both stages together, in s (default {S.duration_s:g})")
    p.add_argument("--first-s", type=_float, default=S.first_s,
                   help=f"of it, the first, population-safe stage, in s (default {S.first_s:g})")
    p.add_argument("--side", choices=("right", "left"), default=None,
                   help="which foot is in the rig (default: the patient's in the record with --patient, else right)")
    kind = p.add_mutually_exclusive_group()
    kind.add_argument("--two-stage", action="store_true",
                      help="the two-stage session instead: one second pattern designed for the first model and the "
                           "poses measured, its acquisition and the joint fit of both (pattern_first.csv, "
                           "session_first.csv, model_first.json, pattern_second.csv, session_second.csv, model.json)")
    kind.add_argument("--staged", action="store_true",
                      help="as many stages as pay (the default; accepted for the scripts that give it)")
    p.add_argument("--target-cone-deg", type=_float, default=S.target_cone_deg,
                   help=f"stop when both 95 %% cones are within this (default {S.target_cone_deg:g} deg; not with "
                        "--two-stage)")
    p.add_argument("--patient-id", default=None, help="pseudonymous patient id stored in the model (no names)")
    p.add_argument("--rig-id", default=None, help="id of this rig stored in the sessions and the model")
    p.add_argument("--no-refine", action="store_true", help="design: greedy only (skip the Ipopt refinement)")
    p.add_argument("--resume", action="store_true",
                   help="continue a stopped session in DIR as it was started (--two-stage or not): reuse each "
                        "stage's file that is there and whole (a later stage's decision and design are made again "
                        "from the fits reused); a cut-off session is kept under a new name "
                        "(session_*.stopped-N.csv) and acquired again")
    p.add_argument("--rig", required=True, metavar="sim|emulator|SERIAL_PORT",
                   help="sim: in-process digital twin; emulator: the real firmware on an emulated ATmega2560; "
                        "otherwise a serial port (e.g. /dev/ttyACM0)")
    p.add_argument("--sim-axes", default=None, metavar="TZ,TY,PZ,PY",
                   help="hidden patient axes (deg) for sim/emulator (default 10,79,42,22)")
    p.add_argument("--backlash-deg", type=non_negative, default=0.0, help="sim/emulator: worm-gear backlash (deg)")
    p.add_argument("--sim-fast", action="store_true", help="sim only: run the twin on simulated time")
    p.add_argument("--sim-seed", type=int, default=None, metavar="N",
                   help="sim only: the twin's unit-to-unit spread (its worm gears' friction drawn from this seed)")
    p.add_argument("--rig-config", metavar="RIG.toml", default=None,
                   help="gimbal limits (default: built-in limits, docs/formats.md#rig-toml)")
    p.add_argument("--home", action="store_true",
                   help="home before each acquisition, in its connection (as 'acquire --home'): needed where every "
                        "connection is a fresh board (--rig sim or emulator, a Mega2560 that resets when the port opens)")
    p.add_argument("--confirm", action="store_true",
                   help="with --home: the operator confirms on the command line that the foot is strapped at neutral")
    p.add_argument("--state-dir", metavar="DIR", default=None,
                   help="where the host keeps each rig's confirmed zero and last pose (as 'acquire --state-dir')")
    p.add_argument("--force", action="store_true",
                   help="start afresh in a DIR that holds an earlier session: its patterns and models are replaced, "
                        "its recorded sessions kept under new names (session_*.earlier-N.csv)")
    add_current_limit_option(p)
    add_patient_option(p, "the session (its foot, its id in the models and the ROM the acquisitions keep inside "
                          "from the record)")
    p.set_defaults(func=run, session_parser=p)


def _given_options(args: argparse.Namespace) -> list[str]:
    """The options of this call that differ from their defaults, as command-line words."""
    words: list[str] = []
    for action in args.session_parser._actions:
        if not action.option_strings or action.dest in ("help", "resume", "force"):
            continue
        value = getattr(args, action.dest)
        if value == action.default:
            continue
        words += [action.option_strings[0]] if isinstance(value, bool) else [action.option_strings[0], str(value)]
    return words


def request(args: argparse.Namespace) -> SessionRequest:
    """The options as a session request (bad input refused by the pipeline, before anything moves)."""
    rom = Rom.parse(args.rom)                            # bad input before anything is written or moved
    if args.confirm and not args.home:
        raise BadInput("confirms neutral for homing: give it with --home", where="--confirm")
    if args.two_stage and args.target_cone_deg != S.target_cone_deg:
        raise BadInput("stops a session of as many stages as pay; a --two-stage session always makes two",
                       where="--target-cone-deg")
    axes = parse_axes(args.sim_axes, "--sim-axes") if args.sim_axes is not None else None
    rig = RigSpec(args.rig, axes, args.side, args.backlash_deg, args.sim_fast, sim_seed=args.sim_seed,
                  config=args.rig_config, state_dir=args.state_dir, rig_id=args.rig_id,
                  home_first=confirmer(args) if args.home else None)
    return SessionRequest(args.out, rig, rom, args.duration_s, args.first_s, args.patient_id, not args.no_refine,
                          args.resume, args.force, patient=patient_ref(args), staged=not args.two_stage,
                          target_cone_deg=args.target_cone_deg, current_limit_a=args.current_limit_a)


def show(result) -> None:
    """A finished stage's result, as its own command prints it."""
    if isinstance(result, DesignResult):
        cli_design.print_result(result)
    elif isinstance(result, IdentifyResult):
        cli_identify.print_result(result)
    elif isinstance(result, NextStageResult):
        n = result.next
        if n.proceed:
            sd = n.predicted_sd_deg
            print(f"stage {n.index}: {n.kind.value}, {n.budget_s:g} s, {len(n.poses_deg)} poses; predicted bound TTJ "
                  f"{sd['ttj']:.3f}, STJ {sd['stj']:.3f} deg; wrote {result.path}")
        else:
            print(f"stage {n.index}: none: {n.stop.value}" + (f" ({result.refused})" if result.refused else ""))


def _why(res) -> str:
    """The figures behind a staged session's stop reason."""
    m, req = res.model, res.request
    cones = f"95 % cones TTJ {m.ttj_ci95_deg:.3f}, STJ {m.stj_ci95_deg:.3f} deg"
    if res.stopped_because is StopReason.TARGET:
        return f"{cones}, both within {req.target_cone_deg:g} deg"
    if res.stopped_because is StopReason.BUDGET:
        return f"{cones}; too little of the {req.duration_s:g} s left for another stage"
    return f"{cones}; " + next((d["refused"] for d in res.decisions if d.get("refused")), "")


def run(args: argparse.Namespace) -> int:
    req = request(args)
    with Display("session") as shown:
        res = session(replace(req, controls=Controls(**shown.callbacks(), result=show)))
    stop = res.stop
    if stop is not None:
        resume = " ".join(shlex.quote(w) for w in ["ankle-ocp", "session", *_given_options(args), "--resume"])
        how = resume
        if stop.redo is not None and isinstance(stop.redo.request, NextStageRequest):
            # a later stage's pattern not driven: resuming designs it again from the same fits
            afresh = " ".join(shlex.quote(w) for w in ["ankle-ocp", "session", *_given_options(args), "--force"])
            how = f"{afresh} with other options (e.g. a narrower --rom; resuming alone repeats the refusal)"
        elif stop.redo is not None:
            # a refused fit or design, or a pattern not driven: resuming alone would refuse it again
            cmd = cli_design.words if isinstance(stop.redo.request, DesignRequest) else cli_identify.words
            by_hand = " ".join(shlex.quote(w) for w in ["ankle-ocp", *cmd(stop.redo.request), "--force"])
            how = f"{by_hand} with other options (resuming alone repeats the refusal), then {resume}"
        if req.patient is not None:
            how += f" (the session is registered for patient {req.patient.pid} when it completes)"
        total = "" if req.staged else "/6"
        raise StageStopped(f"stopped at stage {stop.index}{total} ({stop.stage.title}): {stop.reason}; kept in "
                           f"{res.folder}: {', '.join(stop.kept)}; continue with: {how}", stop.exit_code)
    if req.staged:
        n = len(res.acquisitions) + sum(s.reused and s.stage.recorded for s in res.stages)
        print(f"session: done after {n} stage(s): {res.stopped_because.value} ({_why(res)}); {res.folder} holds "
              f"every stage's files and model.json (ankle-ocp plan {res.folder})")
        return said_recorded("session", res.recorded)
    print(f"session: done: {res.folder} holds both sessions, both patterns and model.json (ankle-ocp plan {res.folder})")
    return said_recorded("session", res.recorded)
