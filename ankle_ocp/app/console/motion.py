"""One motion at a time, in a worker thread, with the page's stop button and the dead-man rule.

:meth:`MotionRunner.start` runs ``work(controls, prompt)`` in a thread: ``controls`` is the
streaming loop's :class:`hil.stream.Controls` (a stop event; an observer that feeds the live view
and notes when the soft stop began), ``prompt(text)`` asks the controlling page a yes/no question
(the neutral confirmation) and waits for the answer. While the motion lasts a watchdog thread sets
the stop event when the controlling page's heartbeat has been missing for
:data:`~ankle_ocp.app.console.lease.DEADMAN_S` (tab closed, laptop asleep, network gone): the same
soft stop and park as the stop button and Ctrl-C.
"""
from __future__ import annotations

import datetime as dt
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable

from ankle_ocp.app.console.lease import DEADMAN_S, Lease
from ankle_ocp.app.console.live import Fanout
from ankle_ocp.errors import BadInput
from hil.base import RigBusy, RigError
from hil.executor import RunAborted
from hil.homing import NotHomed
from hil.stream import OPERATOR_STOP, Controls, OperatorStop, TickRow

#: how often the dead-man watchdog looks at the heartbeat (s)
WATCH_S = 0.02
#: the neutral confirmation waits this long for the page (s), then counts as not confirmed
PROMPT_S = 300.0
DEADMAN_REASON = f"dead-man: no heartbeat from the controlling page for {DEADMAN_S:g} s"


class MotionBusy(Exception):
    """A motion is already running."""


def _now() -> str:
    return dt.datetime.now().astimezone().isoformat(timespec="seconds")


@dataclass
class Motion:
    """What the pages show about the current or last motion (times are wall-clock seconds)."""

    id: int
    kind: str                                   #: home, run
    what: str                                   #: one line: "run of plan.csv (visit 2 of P0042)"
    state: str = "starting"                     #: starting, waiting, moving, stopping, done, stopped, failed, refused
    started: str = field(default_factory=_now)
    message: str = ""
    advice: str = ""                            #: what to do next (home, reconnect, ...)
    prompt: str | None = None                   #: the question the controlling page must answer
    stop_source: str | None = None              #: button, dead-man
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
        d = {k: getattr(self, k) for k in ("id", "kind", "what", "state", "started", "message", "advice", "prompt",
                                            "stop_source", "stop_reason", "stop_requested_at", "soft_stop_began_at", "deadman_silence_s",
                                            "result", "ticks")}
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
    def _observer(self, m: Motion) -> Callable[[TickRow], None]:
        fan = self.fanout.observe

        def observe(row: TickRow) -> None:
            m.ticks += 1
            if row.phase == "stop" and m.soft_stop_began_at is None:
                m.soft_stop_began_at = time.time()
            fan(row)
        return observe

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

    def _run(self, m: Motion, work) -> None:
        controls = Controls(stop=self._stop, observer=self._observer(m))
        m.state = "moving"
        self.on_change(m)
        try:
            m.result = work(controls, self._prompt(m)) or {}
            m.state, m.message = "done", m.result.get("message", "done")
        except OperatorStop as exc:
            m.state = "stopped"
            m.stop_reason = DEADMAN_REASON if m.stop_source == "dead-man" else OPERATOR_STOP
            partial = getattr(exc, "partial", None)
            m.result = {"report": partial.to_dict()} if hasattr(partial, "to_dict") else {}
            m.message = f"stopped: {m.stop_reason}; soft stop done, back at neutral"
        except RunAborted as exc:
            m.state, m.stop_reason, m.message = "stopped", str(exc), str(exc)
            m.result = {"report": exc.report.to_dict()} if exc.report is not None else {}
            m.advice = "check the rig and the foot, then home before the next run"
        except NotHomed as exc:
            m.state, m.message, m.advice = "refused", str(exc), "home the rig (Home), then try again"
        except KeyboardInterrupt as exc:         # a stop while homing asked for confirmation
            m.state, m.message = "stopped", str(exc) or "interrupted"
        except BadInput as exc:
            m.state, m.message = "refused", str(exc)
        except RigBusy as exc:
            m.state, m.message = "failed", str(exc)
            m.advice = "the rig is driven by another program: wait for it or stop it there, then try again"
        except RigError as exc:
            m.state, m.message = "failed", str(exc)
            m.advice = "check the cable and the power of the rig, then Reconnect (try again)"
        except Exception as exc:                 # a bug: one line on the page, the trace on the server
            traceback.print_exc()
            m.state, m.message = "failed", f"internal error: {exc.__class__.__name__}: {exc}"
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
