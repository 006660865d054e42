"""The whole clinical workflow in one session folder: acquire → identify → plan → run → report.

Each stage reads what the previous stages left in the folder (:mod:`ankle_ocp.app.session_folder`) and
writes its own file there, exactly as the separate commands would (``ankle-ocp acquire``,
``identify``, ``plan``, ``run``, ``report``), so a session can be continued or redone one stage at a
time. :func:`run_demo` strings them together for a synthetic patient on the simulated rig (or the
emulated firmware) — what ``ankle-ocp demo`` and ``make demo`` run: by default the acquisition a
patient would get, ``ankle-ocp session`` (designed, stages while they pay, each guarded by its joint-space
envelope), then plan, run and report.

Where a stage loads the patient model for the rig (plan, run) it checks it against the foot in the
rig and the rig's id (:func:`ankle_ocp.model.check_compatibility`) and reports the warnings.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator

from rich.console import Console

from ankle_ocp.app.cliutil import Progress
from ankle_ocp.app.pipeline import acquisitions, identifications, plans, reports, runs, sessions
from ankle_ocp.app.pipeline import (AcquireRequest, Controls, IdentifyRequest, Outcome, PlanRequest, ReportRequest,
                                    RigSpec, RunRequest, SessionRequest)
from ankle_ocp.app.pipeline.common import fmt_axes
from ankle_ocp.app.session_folder import FILES, TWO_STAGE_FILES, SessionFolder
from ankle_ocp.errors import AnkleOcpError, BadInput
from ankle_ocp.formats.pattern import parse_pattern
from ankle_ocp.model import PatientModel, axis_angle_between_deg, check_compatibility, check_physical
from hil import rig as rigs
from hil.emulator_rig import build_emulator
from hil.executor import RunAborted
from identification.report_text import summary
from trajectories.protocol import DEFAULT_PROTOCOL, END_KEYS, Protocol

#: the synthetic demo patient: deliberately not the textbook axes (TTJ tilted and externally
#: rotated, STJ flatter and more medially deviated than average)
DEMO_AXES = (14.0, 72.0, 35.0, 28.0)
DEMO_SIDE = "left"
DEMO_PATIENT_ID = "DEMO-001"
#: the pattern of ``demo --continuous`` and of a demo given a pattern (acquired without an envelope)
DEMO_PATTERN = "paper"
#: the shortened protocol of the real-time demo: every exercise of the default protocol, once
SHORT_REPS = 1
SHORT_REST_S = 1.0
SHORT_HOLD_S = 0.5


# --------------------------------------------------------------------------------------------
# Console and progress (rich, with a plain fallback)
# --------------------------------------------------------------------------------------------
class Reporter:
    """Prints steps and drives rich progress bars; ``quiet`` for tests."""

    def __init__(self, quiet: bool = False, console=None):
        self.quiet = quiet
        self.times: list[tuple[str, float]] = []
        self.console = console
        if self.console is None and not quiet:
            self.console = Console(highlight=False)

    def print(self, text: str = "", style: str | None = None) -> None:
        if self.quiet:
            return
        self.console.print(text, style=style, markup=False)

    def rule(self, text: str) -> None:
        if not self.quiet:
            self.console.rule(text, style="cyan")

    def warn(self, text: str) -> None:
        self.print(f"warning: {text}", style="bold yellow")

    @contextlib.contextmanager
    def step(self, title: str, total: float | None = None, unit: str = "") -> Iterator[Callable[[float, float | None], None]]:
        """A timed step with a progress bar; yields ``update(done, total=None)``."""
        with self.timed(title):
            if self.quiet:
                yield lambda done, tot=None: None
                return
            with Progress(title, total, console=self.console, unit=unit) as bar:
                yield bar.update
                bar.finish()

    @contextlib.contextmanager
    def timed(self, title: str) -> Iterator[None]:
        """A timed step without a bar (for steps that print their own lines; silenced when quiet)."""
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()) if self.quiet else contextlib.nullcontext():
            yield
        self.times.append((title, time.perf_counter() - t0))


# --------------------------------------------------------------------------------------------
# Folder
# --------------------------------------------------------------------------------------------
def prepare_folder(out: str | Path, force: bool) -> SessionFolder:
    """Make/clear the session folder: refuse a non-empty one without ``force``.

    With ``force`` only this toolkit's session files (``FILES``, ``TWO_STAGE_FILES``) are removed;
    anything else the folder holds is left alone.
    """
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise BadInput("exists and is not a folder", file=str(root), where="--out")
    if root.exists() and any(root.iterdir()):
        if not force:
            raise BadInput("folder is not empty; pass --force to replace its session files", file=str(root), where="--out")
        for name in [*FILES.values(), *TWO_STAGE_FILES.values()]:
            for p in (root / name, root / (name + ".tmp")):
                if p.is_file():
                    p.unlink()
    root.mkdir(parents=True, exist_ok=True)
    return SessionFolder(root)


# --------------------------------------------------------------------------------------------
# Stages: each the pipeline's own (ankle_ocp.app.pipeline), with the demo's rigs and lines
# --------------------------------------------------------------------------------------------
def demo_rig(rig, rig_id: str | None) -> RigSpec:
    """The demo's rigs are newly made simulated boards whose foot is strapped at its true neutral:
    each is homed as ``run/acquire --home --confirm`` would (no past pose), then its zero checked
    and, after the motion, its last pose stored."""
    return RigSpec(rig_id if rig_id in rigs.SIM_SPECS else "sim", rig_id=rig_id or "sim", home_first=lambda text: True)


def stage_acquire(folder: SessionFolder, rig, pattern: str, rep: Reporter, *, comments: list[str] | None = None,
                  rig_id: str | None = None, continuous_s: float | None = None):
    """Stop-and-go acquisition of ``pattern``, or with ``continuous_s`` the pattern swept for that
    long with every telemetry row recorded (``acquire --continuous --duration-s``), on a new
    simulated board homed first, without an envelope (the twin's patient is synthetic)."""
    req = AcquireRequest(demo_rig(rig, rig_id), folder.path("session"), pattern, envelope=False,
                         continuous=continuous_s is not None, duration_s=continuous_s, force=True,
                         comments=tuple(comments or []))
    title, total, unit = (("Acquisition (continuous)", continuous_s, "s") if continuous_s is not None
                          else ("Acquisition", len(parse_pattern(pattern)), "samples"))
    with rep.step(title, total=total, unit=unit) as update:
        res = acquisitions.acquire(replace(req, controls=Controls(progress=lambda d, t: update(d, t))), rig=rig)
    if res.outcome is not Outcome.COMPLETED:
        raise RunAborted(res.message)
    session = res.session
    if continuous_s is not None:
        rep.print(f"  recorded {session.n} telemetry rows over {session.t_s[-1]:.1f} s sweeping pattern {pattern} "
                  f"-> {folder.path('session')}")
        return session
    rep.print(f"  recorded {session.n} samples (pattern {pattern}) -> {folder.path('session')}")
    rep.print("  no joint-space envelope here: the twin's patient is synthetic. With a patient's foot `ankle-ocp "
              "acquire` keeps every plausible patient inside the ROM and refuses the paper's pattern; "
              "`ankle-ocp session` acquires a designed one")
    return session


def stage_session(folder: SessionFolder, rig: str, axes, rep: Reporter, *, side: str, patient_id: str | None,
                  rig_id: str, realtime: bool = False) -> PatientModel:
    """The designed acquisition and its identification, the session pipeline of ``ankle-ocp
    session`` (the command it stands for is printed): a first pattern safe for 99.9 % of the
    population, acquired inside the population envelope; its model; then, while it pays, a next
    stage designed for the patients the estimate allows, acquired inside their envelope; the joint
    fit into ``model.json``. Each acquisition is a new simulated board homed at the foot's true
    neutral (``--home --confirm``), its zero kept in a state folder of its own for the demo."""
    fast = rig == "sim" and not realtime
    with tempfile.TemporaryDirectory(prefix="ankle-ocp-demo-rig-") as state:
        spec = RigSpec(rig, tuple(axes), side, sim_fast=fast, state_dir=state, rig_id=rig_id,
                       home_first=lambda text: True)
        rep.print(f"  $ ankle-ocp session --out {folder.root} --rig {rig} --sim-axes {fmt_axes(axes)} --side {side} "
                  f"--rig-id {rig_id} --home --confirm --state-dir STATE_DIR --force"
                  + (f" --patient-id {patient_id}" if patient_id else "") + (" --sim-fast" if fast else ""))
        req = SessionRequest(folder.root, spec, patient_id=patient_id, force=True,
                             controls=Controls(echo=lambda line: rep.print("  " + line) if line.startswith("session:")
                                               else None))
        with rep.timed("Designed acquisition + identification"):
            res = sessions.session(req)
    if res.stop is not None:
        raise StageFailed(f"the session stopped at stage {res.stop.index} ({res.stop.stage.title}): "
                          f"{res.stop.reason}", res.stop.exit_code)
    rep.print(f"  session: {len(res.acquisitions)} acquisition(s), stopped because: {res.stopped_because.value}")
    return PatientModel.load(folder.path("model"))


class StageFailed(AnkleOcpError):
    """A stage of the demo stopped (its cause's exit code)."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


def stage_identify(folder: SessionFolder, rep: Reporter, *, side: str, patient_id: str | None,
                   rig_id: str | None = None):
    with rep.step("Identification") as _:
        res = identifications.identify(IdentifyRequest((folder.path("session"),), folder.path("model"), side=side,
                                                       patient_id=patient_id, rig_id=rig_id, force=True))
    for line in summary(res.identification, FILES["session"]).splitlines():
        rep.print("  " + line)
    rep.print(f"  -> {folder.path('model')}")
    return res.identification


def protocol_text(protocol, header: list[str]) -> str:
    """PROTOCOL.toml text of a :class:`~trajectories.protocol.Protocol` (with ``#`` header lines)."""
    lines = [f"# {h}" for h in header]
    lines.append(f"rest_s = {protocol.rest_s:g}")
    lines += ["", "[rom_deg]"] + [f"{k} = {getattr(protocol.rom, k):g}" for k in ("df", "pf", "inv", "ev")]
    for e in protocol.exercises:
        lines += ["", "[[exercise]]", f'kind = "{e.kind}"']
        lines += [f"{k} = {getattr(e, k):g}" for k in END_KEYS[e.kind]]
        lines += [f"reps = {e.reps}", f"max_speed_dps = {e.max_speed_dps:g}", f"hold_s = {e.hold_s:g}"]
        if e.period_s:
            lines.append(f"period_s = {e.period_s:g}")
    return "\n".join(lines) + "\n"


def shortened(protocol):
    """The default protocol cut down for a real-time demo (every exercise kept, once, short rests)."""
    ex = tuple(dataclasses.replace(e, reps=min(e.reps, SHORT_REPS), hold_s=min(e.hold_s, SHORT_HOLD_S))
               for e in protocol.exercises)
    return dataclasses.replace(protocol, rest_s=min(protocol.rest_s, SHORT_REST_S), exercises=ex)


def stage_protocol(folder: SessionFolder, rep: Reporter, *, short: bool, protocol=None):
    default = Protocol.load(None)
    if protocol is not None:
        text = protocol_text(protocol, ["Protocol given to the workflow (not the default)."])
        rep.print(f"  protocol: {', '.join(f'{e.label} x{e.reps}' for e in protocol.exercises)} (given, not the default)")
    elif short:
        p = shortened(default)
        was = ", ".join(f"{e.label} x{e.reps}" for e in default.exercises)
        text = protocol_text(p, [f"The default protocol ({DEFAULT_PROTOCOL.name}) shortened for the demo:",
                                 f"{SHORT_REPS} repetition of each exercise (default: {was}),",
                                 f"rest {p.rest_s:g} s (default {default.rest_s:g} s), holds at most {SHORT_HOLD_S:g} s."])
        rep.print(f"  protocol: the default protocol SHORTENED for the demo: {SHORT_REPS} rep of each exercise "
                  f"(default {was}), rest {p.rest_s:g} s (default {default.rest_s:g} s), holds <= {SHORT_HOLD_S:g} s")
    else:
        text = DEFAULT_PROTOCOL.read_text()
        rep.print(f"  protocol: the full default protocol ({', '.join(f'{e.label} x{e.reps}' for e in default.exercises)})")
    folder.path("protocol").write_text(text)
    return Protocol.load(folder.path("protocol"))


def _check_model(model, rep: Reporter, side: str | None, rig_id: str | None, stage: str) -> list[str]:
    warnings = check_compatibility(model, side=side, rig_id=rig_id)
    for w in warnings:
        rep.warn(f"{stage}: {w}")
    return warnings


def stage_plan(folder: SessionFolder, rep: Reporter, *, side: str | None = None, rig_id: str | None = None):
    model = check_physical(PatientModel.load(folder.path("model")), str(folder.path("model")))
    _check_model(model, rep, side, rig_id, "plan")
    with rep.step("Planning"):
        res = plans.plan(PlanRequest(folder.root, folder.path("plan"), folder.path("protocol"), force=True))
    plan, s = res.plan, res.plan.summary
    rep.print(f"  {len(plan.t)} samples at {1 / plan.dt:g} Hz, {plan.duration:.1f} s "
              f"({s['ratio_to_toppra']:.3f} x the acceleration-limited bound), planned in {s['plan_time_s']:.1f} s "
              f"-> {folder.path('plan')}")
    return plan


def stage_run(folder: SessionFolder, rig, rep: Reporter, *, side: str | None = None, rig_id: str | None = None,
              comments: list[str] | None = None):
    """The plan run on ``rig`` (a new simulated board, homed first), the model's envelope guarding it;
    a stop raises :class:`~hil.executor.RunAborted` after the report's lines are shown."""
    spec = replace(demo_rig(rig, rig_id), side=side)
    head = ([f"rig_id: {rig_id}"] if rig_id else []) + list(comments or [])
    req = RunRequest(folder.path("plan"), spec, folder.path("run_log"), str(folder.path("model")), force=True)
    with rep.step("Execution", total=1.0, unit="s") as update:
        res = runs.run(replace(req, controls=Controls(progress=lambda done, tot: update(done, tot),
                                                      warn=lambda w: rep.warn(f"run: {w.removeprefix('warning: ')}"))),
                       rig=rig, comments=tuple(head))
    if res.report is not None:
        for line in res.report.summary_lines():
            rep.print("  " + line)
    if res.outcome is not Outcome.COMPLETED:
        raise RunAborted(res.message, res.report)
    return res.report


def stage_report(folder: SessionFolder, rep: Reporter, out: str | Path | None = None, force: bool = True) -> Path:
    with rep.step("Report"):
        path = reports.report(ReportRequest(folder.root, out, force)).path
    rep.print(f"  -> {path} ({path.stat().st_size / 1e6:.1f} MB, self-contained: open it in any browser, offline)")
    return path


# --------------------------------------------------------------------------------------------
# The demo
# --------------------------------------------------------------------------------------------
@dataclass
class DemoResult:
    folder: SessionFolder
    report: Path | None
    wall_s: float
    steps: list[tuple[str, float]] = field(default_factory=list)
    identification: Any = None
    run: Any = None
    short_protocol: bool = False


def run_demo(out: str | Path = "demo-output", *, rig: str = "sim", force: bool = False, realtime: bool = False,
             short: bool | None = None, axes: tuple[float, float, float, float] = DEMO_AXES, side: str = DEMO_SIDE,
             patient_id: str = DEMO_PATIENT_ID, pattern: str | None = None, protocol=None,
             quiet: bool = False, continuous_s: float | None = None) -> DemoResult:
    """Synthetic patient → acquisition on the rig → identification → plan → execution → report.

    The acquisition is the designed ``ankle-ocp session`` (:func:`stage_session`), unless
    ``pattern`` is given or ``continuous_s`` (the pattern, default ``DEMO_PATTERN``, swept for that
    long, every telemetry row recorded): one pattern acquired without an envelope, which only the
    twin's synthetic patient allows.

    ``short`` (default: when the rig runs in real time, i.e. the emulator or ``realtime=True``)
    uses the shortened protocol so the demo stays within two minutes; ``protocol`` (a
    :class:`~trajectories.protocol.Protocol`) replaces the default one altogether.
    """
    t_start = time.perf_counter()
    rep = Reporter(quiet=quiet)
    if rig not in ("sim", "emulator"):
        raise BadInput(f"expected sim or emulator, got {rig!r}", where="--rig")
    live = rig == "emulator" or realtime
    short = live if short is None else short
    folder = prepare_folder(out, force)
    rig_id = rig
    truth = PatientModel(*axes, side=side)

    rep.rule("ankle-ocp demo")
    rep.print(f"Synthetic patient {patient_id}, {side} foot; hidden axes (anatomical, right-foot frame):")
    rep.print(f"  TTJ theta_z = {axes[0]:g} deg, theta_y = {axes[1]:g} deg   STJ phi_z = {axes[2]:g} deg, phi_y = {axes[3]:g} deg"
              f"   (textbook: 10, 80, 42, 20)")
    back = {"sim": "the simulated rig (digital twin with motor dynamics and the firmware's logic, in-process)",
            "emulator": "the real firmware on an emulated ATmega2560 with a simulated plant (simavr)"}[rig]
    clock = ("in real time" if live else "on a simulated clock (faster than real time; --realtime to pace it)")
    rep.print(f"Rig: {back}, {clock}.")
    rep.print(f"Session folder: {folder.root}")
    sim_comments = [f"patient_id: {patient_id}", f"side: {side}",
                    f"sim_axes: {','.join(f'{a:g}' for a in axes)} (hidden demo patient, anatomical angles)"]

    if rig == "emulator":
        with rep.step("Building firmware + emulator (once)"):
            build_emulator()

    rig_kw = {"realtime": realtime} if rig == "sim" else {}
    if pattern is None and continuous_s is None:
        rep.rule("1-2. Designed acquisition and identification (ankle-ocp session, stages while they pay)")
        ident = None
        m = stage_session(folder, rig, axes, rep, side=side, patient_id=patient_id, rig_id=rig_id, realtime=realtime)
        rep.print(f"  -> {', '.join(p.name for p in folder.session_files())}, {folder.path('model').name}")
    else:
        rep.rule("1. Acquisition")
        stage_acquire(folder, rigs.open_rig(rig, axes, side=side, **rig_kw), pattern or DEMO_PATTERN, rep,
                      comments=sim_comments, rig_id=rig_id, continuous_s=continuous_s)
        rep.rule("2. Identification")
        ident = stage_identify(folder, rep, side=side, patient_id=patient_id, rig_id=rig_id)
        m = ident.model
    e_t = axis_angle_between_deg(m.ttj_axis(), truth.ttj_axis())
    e_s = axis_angle_between_deg(m.stj_axis(), truth.stj_axis())
    rep.print(f"  vs the hidden truth: TTJ off by {e_t:.2f} deg (95 % cone {m.ttj_ci95_deg:.2f}), "
              f"STJ off by {e_s:.2f} deg (95 % cone {m.stj_ci95_deg:.2f})")

    rep.rule("3. Plan (default protocol about the identified axes)")
    stage_protocol(folder, rep, short=short, protocol=protocol)
    stage_plan(folder, rep, side=side, rig_id=rig_id)

    rep.rule("4. Execution with tracking")
    run_error = None
    run = None
    try:
        run = stage_run(folder, rigs.open_rig(rig, axes, side=side, **rig_kw), rep, side=side, rig_id=rig_id,
                        comments=sim_comments)
    except Exception as exc:  # still write the report (it shows the faults), then fail
        if not isinstance(exc, AnkleOcpError):
            raise
        run_error = exc
        rep.warn(str(exc))

    rep.rule("5. Report")
    path = stage_report(folder, rep)
    wall = time.perf_counter() - t_start
    res = DemoResult(folder, path, wall, rep.times, ident, run, short)
    rep.rule("done")
    for title, dt in rep.times:
        rep.print(f"  {title:38s} {dt:6.1f} s")
    rep.print(f"  {'total (wall time)':38s} {wall:6.1f} s")
    rep.print(f"Open the report: {path.resolve()}")
    if run_error is not None:
        raise run_error
    return res
