"""``ankle-ocp session``: the designed two-stage acquisition in one step, into one session folder.

    ankle-ocp session --rig sim|emulator|SERIAL_PORT --out DIR [--rom DF,PF,INV,EV] [--duration-s T]
                      [--first-s T1] [--side right|left] [--resume] [--force] ...

Runs the six stages a clinician would otherwise type: the population-safe first pattern
(``design``), its acquisition (``acquire``), its model (``identify``), the second pattern designed
for that model and session (``design --model --session``), its acquisition, and the joint fit of
both sessions. Each stage is the sub-command itself, called with the arguments it would be given
on the command line, so its checks, progress and messages are the same. A stop keeps every file
written and names the stage and the command that continues (``--resume``).
"""
from __future__ import annotations

import argparse
import math
import re
import shlex
import sys
from pathlib import Path

from ankle_ocp.app import cli_design, cli_identify, cli_rig
from ankle_ocp.app.cliutil import non_negative
from ankle_ocp.app.session_folder import FILES, TWO_STAGE_FILES
from ankle_ocp.errors import AnkleOcpError, BadInput, SolverFailure
from ankle_ocp.formats.session import read_session
from ankle_ocp.rom import DEFAULT_ROM, Rom
from identification.design_options import PATH_ROM_TOL_DEG

#: (key, title, file key of its output); the order they run in
STAGES = (
    ("design1", "first design (population-safe)", "pattern_first"),
    ("acquire1", "first acquisition", "session_first"),
    ("identify1", "identification of the first session", "model_first"),
    ("design2", "second design (for that model and session)", "pattern_second"),
    ("acquire2", "second acquisition", "session_second"),
    ("identify2", "joint identification of both sessions", "model"),
)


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
        "session", help="the designed identification in one step: design, acquire, identify, twice, into DIR",
        description="The two-stage designed acquisition in one command: a first pattern safe for 99.9 %% of the "
                    "population prior, its acquisition and model, a second pattern designed for that model and the "
                    "poses already measured, its acquisition, and the joint identification of both sessions; all "
                    "files in the session folder DIR (pattern_first.csv, session_first.csv, model_first.json, "
                    "pattern_second.csv, session_second.csv, model.json). A command of its own rather than "
                    "'acquire --design': acquire records one session from one pattern into one CSV, this designs "
                    "and identifies too and fills a folder. A stop (rig fault, refused fit, Ctrl-C) keeps every "
                    "file and prints the command that continues (--resume).")
    p.add_argument("--out", required=True, metavar="DIR", help="session folder to write")
    p.add_argument("--rom", default=DEFAULT_ROM.text(),
                   help=f"patient range of motion DF,PF,INV,EV in degrees (default {DEFAULT_ROM.text()})")
    p.add_argument("--duration-s", type=_float, default=60.0,
                   help="acquisition time budget of both stages together, in s (default 60)")
    p.add_argument("--first-s", type=_float, default=15.0,
                   help="of it, the first, population-safe stage, in s (default 15)")
    p.add_argument("--side", choices=("right", "left"), default="right", help="which foot is in the rig (default right)")
    p.add_argument("--patient-id", default=None, help="pseudonymous patient id stored in the model (no names)")
    p.add_argument("--rig-id", default=None, help="id of this rig stored in the sessions and the model")
    p.add_argument("--no-refine", action="store_true", help="design: greedy only (skip the Ipopt refinement)")
    p.add_argument("--resume", action="store_true",
                   help="continue a stopped session in DIR: reuse each stage's file that is there and whole; a "
                        "cut-off session is kept under a new name (session_*.stopped-N.csv) and acquired again")
    p.add_argument("--rig", required=True, metavar="sim|emulator|SERIAL_PORT",
                   help="sim: in-process digital twin; emulator: the real firmware on an emulated ATmega2560; "
                        "otherwise a serial port (e.g. /dev/ttyACM0)")
    p.add_argument("--sim-axes", default=None, metavar="TZ,TY,PZ,PY",
                   help="hidden patient axes (deg) for sim/emulator (default 10,79,42,22)")
    p.add_argument("--backlash-deg", type=non_negative, default=0.0, help="sim/emulator: worm-gear backlash (deg)")
    p.add_argument("--sim-fast", action="store_true", help="sim only: run the twin on simulated time")
    p.add_argument("--rig-config", metavar="RIG.toml", default=None,
                   help="gimbal limits (default: built-in limits, interfaces.md)")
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
    p.set_defaults(func=run, session_parser=p)


def _inner_parser() -> argparse.ArgumentParser:
    """The sub-commands the stages call, parsed exactly as on the command line."""
    parser = argparse.ArgumentParser(prog="ankle-ocp")
    sub = parser.add_subparsers(dest="command")
    for module in (cli_design, cli_rig, cli_identify):
        module.register(sub)
    return parser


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


def _whole(path: Path) -> bool:
    """A session file that the acquisition closed properly (not stopped, not cut off)."""
    try:
        h = read_session(path).header
    except BadInput:
        return False
    return h.stopped is None and h.complete is not None


def _set_aside(path: Path, tag: str) -> Path:
    """Rename a recorded session out of the way (``NAME.TAG-N.csv``), never deleting it."""
    n = 1
    while (aside := path.with_name(f"{path.stem}.{tag}-{n}{path.suffix}")).exists():
        n += 1
    path.rename(aside)
    return aside


class PathUnsafe(SolverFailure):
    """A designed pattern not driven: its path is not shown to stay inside the ROM (exit 3)."""


def check_path_excess(pattern: Path) -> None:
    """Refuse (exit 3) to drive a designed pattern whose header does not say that its path stays in
    the ROM, and is safe for 99.9 % of the population it was designed for: ``design`` only warns
    about the first, and here no one reads the warning before the rig moves."""
    try:
        header = [ln for ln in pattern.read_text().splitlines() if ln.startswith("#")]
    except (OSError, UnicodeDecodeError):
        header = []
    found = [m.group(1) for ln in header if (m := re.search(r"along the path between them (\S+) deg", ln))]
    try:
        excess = float(found[-1])
    except (IndexError, ValueError):
        raise PathUnsafe(f"{pattern}: its header does not give the path's excess beyond the ROM (not a pattern "
                         "of 'ankle-ocp design'?); not driven") from None
    if not excess <= PATH_ROM_TOL_DEG:
        raise PathUnsafe(f"{pattern}: the path between its poses leaves the ROM by {excess:.2f} deg for a patient "
                         f"the design's prior allows (at most {PATH_ROM_TOL_DEG:g} deg); not driven: design it "
                         "again with a --rom inside the patient's range or a longer first stage")
    if not any(re.search(r"\): 99\.9 % safe established", ln) for ln in header):
        raise PathUnsafe(f"{pattern}: its header does not show the path safe for 99.9 % of the patients it may meet "
                         "(design's population-safety line); not driven")


def check_resumed(paths: dict[str, Path], args: argparse.Namespace) -> None:
    """``--resume`` continues the session it finds: refuse (exit 2) when a pattern already in the
    folder was designed for another foot, ROM or time budget than this call's options say."""
    rom = Rom.parse(args.rom)
    want = {"pattern_first": args.first_s, "pattern_second": args.duration_s - args.first_s}
    for key, budget in want.items():
        path = paths[key]
        if not path.exists():
            continue
        try:
            head = " ".join(ln for ln in path.read_text().splitlines() if ln.startswith("#"))
        except (OSError, UnicodeDecodeError):
            continue                                     # the stage itself reports an unreadable file
        side = re.search(r"; side (right|left)\b", head)
        r = re.search(r"rom_deg DF,PF,INV,EV = ([-\d.,]+); duration budget ([-\d.]+) s", head)
        found = []
        if side and side.group(1) != args.side:
            found.append(f"the {side.group(1)} foot (--side {args.side})")
        if r and tuple(float(x) for x in r.group(1).split(",")) != (rom.df, rom.pf, rom.inv, rom.ev):
            found.append(f"ROM {r.group(1)} (--rom {args.rom})")
        if r and not math.isclose(float(r.group(2)), budget, abs_tol=1e-6):
            found.append(f"a {float(r.group(2)):g} s budget (this call: {budget:g} s)")
        if found:
            raise BadInput(f"was designed for {' and '.join(found)}: --resume continues the session in the folder "
                           "with the options it was started with; give those, or --force to start afresh",
                           file=str(path), where="--resume")


def run(args: argparse.Namespace) -> int:
    Rom.parse(args.rom)                                  # bad input before anything is written or moved
    for name, v in (("--duration-s", args.duration_s), ("--first-s", args.first_s)):
        if not (math.isfinite(v) and v > 0):
            raise BadInput(f"expected a positive duration in seconds, got {v:g}", where=name)
    if args.first_s >= args.duration_s:
        raise BadInput(f"the first stage ({args.first_s:g} s) must be shorter than the whole --duration-s "
                       f"({args.duration_s:g} s): the second stage gets the rest", where="--first-s")
    if args.confirm and not args.home:
        raise BadInput("confirms neutral for homing: give it with --home", where="--confirm")
    folder = Path(args.out)
    if folder.exists() and not folder.is_dir():
        raise BadInput("is not a folder (expected the session folder to write)", file=str(folder), where="--out")
    paths = {f: folder / {**FILES, **TWO_STAGE_FILES}[f] for _, _, f in STAGES}
    present = [p.name for p in paths.values() if p.exists()]
    if present and not (args.resume or args.force):
        raise BadInput(f"already holds {', '.join(present)}: --resume continues that session, --force replaces "
                       "its patterns and models (recorded sessions are kept under new names)", file=str(folder), where="--out")
    if args.resume:
        check_resumed(paths, args)
    rig_words = ["--rig", args.rig] + (["--sim-axes", args.sim_axes] if args.sim_axes else []) \
        + (["--backlash-deg", str(args.backlash_deg)] if args.backlash_deg else []) \
        + (["--sim-fast"] if args.sim_fast else []) + (["--rig-config", args.rig_config] if args.rig_config else []) \
        + (["--home"] if args.home else []) + (["--confirm"] if args.confirm else []) \
        + (["--state-dir", args.state_dir] if args.state_dir else []) + (["--rig-id", args.rig_id] if args.rig_id else [])
    inner = _inner_parser()
    cli_rig._rig_kwargs(inner.parse_args(["acquire", *rig_words, "--out", str(paths["session_first"])]))
    folder.mkdir(parents=True, exist_ok=True)
    force = ["--force"] if args.force else []
    common = ["--rom", args.rom, "--side", args.side, "--no-next"] + (["--rig", args.rig_config] if args.rig_config else []) \
        + (["--no-refine"] if args.no_refine else [])
    ident = ["--side", args.side] + (["--patient-id", args.patient_id] if args.patient_id else []) \
        + (["--rig-id", args.rig_id] if args.rig_id else [])
    p = {k: str(v) for k, v in paths.items()}
    argv = {
        "design1": ["design", *common, "--duration-s", str(args.duration_s), "--first-s", str(args.first_s)],
        # the joint-space envelope of each acquisition: the population's, then the patients the first model allows
        "acquire1": ["acquire", *rig_words, "--pattern", p["pattern_first"], "--rom", args.rom, "--side", args.side],
        "identify1": ["identify", p["session_first"], *ident],
        "design2": ["design", *common, "--model", p["model_first"], "--session", p["session_first"],
                    "--duration-s", str(args.duration_s - args.first_s)],
        "acquire2": ["acquire", *rig_words, "--pattern", p["pattern_second"], "--rom", args.rom, "--side", args.side,
                     "--model", p["model_first"]],
        "identify2": ["identify", p["session_first"], p["session_second"], *ident],
    }
    resume = " ".join(shlex.quote(w) for w in ["ankle-ocp", "session", *_given_options(args), "--resume"])
    for k, (key, title, out_key) in enumerate(STAGES, 1):
        out = paths[out_key]
        recorded = key.startswith("acquire")
        if out.exists():
            if args.resume and (not recorded or _whole(out)):
                print(f"session: stage {k}/6 {title}: using {out}")
                continue
            if recorded:                                # recorded data is never replaced, even with --force
                aside = _set_aside(out, "stopped" if args.resume else "earlier")
                print(f"session: stage {k}/6 {title}: {out.name} {'was cut off' if args.resume else 'is kept'}; "
                      f"kept as {aside.name}")
        print(f"session: stage {k}/6 {title} -> {out}")
        sys.stdout.flush()
        ns = inner.parse_args(argv[key] + ["--out", str(out)] + ([] if recorded else force))
        written = [q.name for q in paths.values() if q.exists()]
        try:
            if recorded:
                check_path_excess(Path(ns.pattern))
            ns.func(ns)
        except (AnkleOcpError, KeyboardInterrupt) as exc:
            kept = [q.name for q in paths.values() if q.exists()]
            if not kept and not written:
                raise                                   # nothing written yet: the stage's own message and code
            code = getattr(exc, "exit_code", 130)
            what = str(exc) or "interrupted (motors stopped)"
            how = resume
            redo = STAGES[k - 2] if isinstance(exc, PathUnsafe) else STAGES[k - 1] if code == 3 and not recorded else None
            if redo is not None:
                # a refused fit or design, or a pattern not driven: resuming alone would refuse it again
                by_hand = [w for w in ["ankle-ocp", *argv[redo[0]], "--out", str(paths[redo[2]]), "--force"]
                           if w != "--no-next"]
                how = (f"{' '.join(shlex.quote(w) for w in by_hand)} with other options (resuming alone repeats "
                       f"the refusal), then {resume}")
            raise StageStopped(f"stopped at stage {k}/6 ({title}): {what}; kept in {folder}: {', '.join(kept)}; "
                               f"continue with: {how}", code) from None
    print(f"session: done: {folder} holds both sessions, both patterns and model.json (ankle-ocp plan {folder})")
    return 0
