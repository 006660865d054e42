"""One motion at a time, in a worker thread, with the page's stop button and the dead-man rule.

:meth:`MotionRunner.start` runs ``work(controls, prompt)`` in a thread: ``controls`` is the
pipeline's :class:`~ankle_ocp.app.pipeline.Controls` (the stop event and the telemetry observer
that reach the streaming loop, progress, step and echo callbacks that the pages show),
``prompt(text)`` asks the controlling page a yes/no question (the neutral confirmation) and waits
for the answer. ``work`` calls one stage of the pipeline and returns what the page shows, its
``outcome`` an :class:`~ankle_ocp.app.pipeline.Outcome`. While the motion lasts a watchdog thread
sets the stop event when the controlling page's heartbeat has been missing for
:data:`~ankle_ocp.app.console.lease.DEADMAN_S` (tab closed, laptop asleep, network gone): the same
soft stop and park as the stop button and Ctrl-C.

A rig that cannot be driven is said as one of :data:`RIG_PROBLEMS` with what to do (home, check the
rig again), from the rig's own exception types.
"""
from __future__ import annotations

import datetime as dt
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from ankle_ocp.app.console.lease import DEADMAN_S, Lease
from ankle_ocp.app.console.live import Fanout
from ankle_ocp.app.pipeline import Controls, Outcome
from ankle_ocp.errors import BadInput
from hil.base import RigBusy, RigError, RigRefused
from hil.homing import NotHomed
from hil.stream import OPERATOR_STOP, OperatorStop, TickRow

log = logging.getLogger("ankle_ocp.console")

#: how often the dead-man watchdog looks at the heartbeat (s)
WATCH_S = 0.02
#: the neutral confirmation waits this long for the page (s), then counts as not confirmed
PROMPT_S = 300.0
#: the lines of a stage's echo kept for the page
KEEP_LINES = 40
DEADMAN_REASON = f"dead-man: no heartbeat from the controlling page for {DEADMAN_S:g} s"
#: what the page says about a rig that cannot be driven, and what it offers
RIG_PROBLEMS = {
    "busy": "the rig is driven by another program (the port lock): wait for it to finish or stop it there, then "
            "Check the rig",
    "absent": "the rig does not answer: check its cable and its power, then Check the rig (reconnect)",
    "faulted": "the rig reports a fault: check the rig and the foot (release the stop button), then Home",
    "not homed": "the rig's zero is not confirmed: Home (confirm neutral), then try again",
}


class MotionBusy(Exception):
    """A motion is already running."""


def _now() -> str:
    return dt.datetime.now().astimezone().isoformat(timespec="seconds")


def rig_problem(exc: BaseException) -> str | None:
    """Which of :data:`RIG_PROBLEMS` an exception of a stage means (None: not the rig's)."""
    if isinstance(exc, RigBusy):
        return "busy"
    if isinstance(exc, NotHomed):
        return "not homed"
    if isinstance(exc, RigRefused):
        return "faulted"
    if isinstance(exc, RigError):
        return "absent"
    if isinstance(exc, BadInput) and exc.where == "--rig":      # no such serial port (unplugged)
        return "absent"
    return None


@dataclass
class Motion:
    """What the pages show about the current or last motion (times are wall-clock seconds)."""

    id: int
    kind: str                                   #: home, session, run, check
    what: str                                   #: one line: "run of visit 2 of P0042"
    state: str = "starting"                     #: starting, waiting, moving, stopping, done, stopped, failed, refused
    started: str = field(default_factory=_now)
    message: str = ""
    advice: str = ""                            #: what to do next (home, check the rig, ...)
    rig_problem: str | None = None              #: busy, absent, faulted, not homed
    prompt: str | None = None                   #: the question the controlling page must answer
    step: str = ""                              #: the stage's current step (a session's stage, a design's step)
    progress: tuple[float, float] | None = None  #: (done, total) of the current step
    lines: list[str] = field(default_factory=list)
    stop_source: str | None = None              #: button, dead-man, server shutdown
    stop_reason: str | None = None
    stop_requested_at: float | None = None      #: time.time() when the stop was asked
    soft_stop_began_at: float | None = None     #: time.time() of the first soft-stop tick
    deadman_silence_s: float | None = None      #: how long the heartbeat had been missing when the dead-man tripped
    result: dict = field(default_factory=dict)
    ticks: int = 0

    @property
    def active(self) -> bool:
        return self.state in ("starting", "waiting", "moving", "stopping")

    def public(self) -> dict:
        d = {k: getattr(self, k) for k in ("id", "kind", "what", "state", "started", "message", "advice", "rig_problem",
                                            "prompt", "step", "progress", "stop_source", "stop_reason",
                                            "stop_requested_at", "soft_stop_began_at", "deadman_silence_s", "result",
                                            "ticks")}
        d["lines"] = self.lines[-8:]
        d["active"] = self.active
        return d


class MotionRunner:
    """The console's one motion (see the module docstring). ``on_change(motion)`` is called from
    the worker thread whenever the motion's state changes (the server forwards it to the pages)."""

    def __init__(self, fanout: Fanout, lease: Lease, on_change: Callable[[Motion], None] = lambda m: None):
        self.fanout = fanout
        self.lease = lease
        self.on_change = on_change
        self.motion: Motion | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._answer: threading.Event = threading.Event()
        self._yes = False
        self._thread: threading.Thread | None = None
        self._ids = 0

    @property
    def active(self) -> bool:
        m = self.motion
        return m is not None and m.active

    def start(self, kind: str, what: str, work: Callable[[Controls, Callable[[str], bool]], dict]) -> Motion:
        with self._lock:
            if self.active:
                raise MotionBusy(f"{self.motion.what} is still {self.motion.state}")
            self._ids += 1
            self.motion = m = Motion(self._ids, kind, what)
            self._stop = threading.Event()
            self._answer = threading.Event()
            self._thread = threading.Thread(target=self._run, args=(m, work), name=f"console-{kind}", daemon=True)
            self._thread.start()
        threading.Thread(target=self._watch, args=(m, self._stop), name="console-deadman", daemon=True).start()
        return m

    def join(self, timeout: float | None = None) -> None:
        t = self._thread
        if t is not None:
            t.join(timeout)

    # --- from the pages ----------------------------------------------------------------------
    def request_stop(self, source: str) -> bool:
        """The stop button (``button``) or the dead-man (``dead-man``): True if a motion was stopping."""
        m = self.motion
        if m is None or not m.active or self._stop.is_set():
            return False
        m.stop_source, m.stop_requested_at = source, time.time()
        self._stop.set()
        self._answer.set()                       # a pending question counts as not confirmed
        if m.state == "moving":
            m.state = "stopping"
        self.on_change(m)
        return True

    def answer(self, yes: bool) -> bool:
        m = self.motion
        if m is None or m.prompt is None:
            return False
        self._yes = bool(yes)
        self._answer.set()
        return True

    # --- the worker ----------------------------------------------------------------------------
    def _controls(self, m: Motion) -> Controls:
        fan = self.fanout.observe
        last = [0.0]

        def observe(row: TickRow) -> None:
            m.ticks += 1
            if row.phase == "stop" and m.soft_stop_began_at is None:
                m.soft_stop_began_at = time.time()
            fan(row)

        def changed(force: bool = False) -> None:          # at most 5 state pushes a second from progress
            now = time.monotonic()
            if force or now - last[0] > 0.2:
                last[0] = now
                self.on_change(m)

        def progress(done: float, total: float) -> None:
            m.progress = (float(done), float(total))
            changed()

        def step(text: str) -> None:
            m.step = text
            changed(True)

        def echo(line: str) -> None:
            m.lines = (m.lines + [line])[-KEEP_LINES:]
            if line.startswith("session: stage"):
                m.step, m.progress = line.removeprefix("session: ").split(" -> ")[0], None
            changed(True)

        return Controls(stop=self._stop, observer=observe, progress=progress, step=step, echo=echo, warn=echo)

    def _prompt(self, m: Motion) -> Callable[[str], bool]:
        def ask(text: str) -> bool:
            if self._stop.is_set():
                return False
            self._yes = False
            self._answer.clear()
            m.prompt, m.state = text, "waiting"
            self.on_change(m)
            self._answer.wait(PROMPT_S)
            m.prompt, m.state = None, "moving"
            self.on_change(m)
            return self._yes and not self._stop.is_set()
        return ask

    def _stopped(self, m: Motion, detail: str | None = None) -> None:
        m.state = "stopped"
        m.stop_reason = DEADMAN_REASON if m.stop_source == "dead-man" else OPERATOR_STOP
        m.message = f"{m.stop_reason}; soft stop done, back at neutral" + (f" ({detail})" if detail else "")

    def _run(self, m: Motion, work) -> None:
        m.state = "moving"
        self.on_change(m)
        try:
            m.result = work(self._controls(m), self._prompt(m)) or {}
            outcome = m.result.get("outcome", Outcome.COMPLETED)
            message = m.result.get("message")
            if outcome is Outcome.COMPLETED:
                m.state, m.message = "done", message or "done"
            elif outcome is Outcome.OPERATOR:
                self._stopped(m, m.result.get("detail"))
            elif outcome in (Outcome.STOPPED, Outcome.INTERRUPTED):
                m.state, m.stop_reason, m.message = "stopped", message, message or outcome.value
                m.rig_problem = m.result.get("rig_problem")
                m.advice = (RIG_PROBLEMS[m.rig_problem] if m.rig_problem else
                            "check the rig and the foot, then home before the next motion")
            else:
                m.state, m.message = "refused", message or outcome.value
            m.advice = m.result.get("advice", m.advice)
        except OperatorStop:
            self._stopped(m)
        except KeyboardInterrupt as exc:          # a stop while homing asked for confirmation
            m.state, m.message = "stopped", str(exc) or "interrupted"
        except (BadInput, RigError) as exc:
            if self._stop.is_set() and m.stop_source is not None:     # a refusal the stop caused (the confirmation withdrawn)
                self._stopped(m, str(exc))
                return
            problem = rig_problem(exc)
            m.state = "refused" if isinstance(exc, BadInput) else "failed"
            m.message, m.rig_problem = str(exc), problem
            m.advice = RIG_PROBLEMS.get(problem, "") if problem else ""
        except Exception as exc:                 # a bug: one line on the page, the trace in the server's log
            log.exception("the console's %s failed", m.kind)
            m.state, m.message = "failed", f"internal error ({exc.__class__.__name__}); the details are in the server's log"
        finally:
            m.prompt = None
            self.on_change(m)

    def _watch(self, m: Motion, stop: threading.Event) -> None:
        """The dead-man rule while ``m`` lasts (also while it waits for the page's confirmation)."""
        while m.active:
            silence = self.lease.silence_s()
            if not stop.is_set() and silence > DEADMAN_S:
                m.deadman_silence_s = silence
                self.request_stop("dead-man")
            time.sleep(WATCH_S)
