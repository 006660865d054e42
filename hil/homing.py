"""Homing and a zero the host can vouch for: ``ankle-ocp home``, and the check before ``run``/``acquire``.

The encoders are incremental: their zero is wherever the rig stood when ZERO was sent, and a reset
of the board (DTR on port open, a brown-out, a power return) restarts the counts at 0 wherever the
rig stands. The worm gears hold the pose while the power is off, so the pose the host saw last is
still the pose after a reset, if nothing drove the rig meanwhile. This module keeps, per rig id, a
small state file on the host (:class:`ZeroStore`): the confirmed zero and the last pose seen, with
the firmware's session number, uptime and "zeroed since reset" flag at that moment.

* :func:`home`: the procedure. Shows the reading, optionally jogs the gimbals slowly by a given
  amount, checks that the pose the host can vouch for is neutral (within :data:`NEUTRAL_TOL_DEG`),
  asks the operator to confirm neutral with the foot strapped, then ZERO in the firmware's homing
  state, and records the confirmed zero.
* :func:`check_zero`: one call before any motion. Refuses (:class:`NotHomed`, exit 2) when the host
  has no confirmed zero for the rig, the board was reset since (its session counter or uptime went
  back, or its "zeroed" flag is clear), another program had a session on it since the host's last
  one, or it reads another pose than the host saw last (beyond :data:`POSE_TOL_DEG`).
* :meth:`ZeroGuard.record`: one call after the motion (whatever its end): stores the last pose.
"""
from __future__ import annotations

import contextlib
import datetime
import json
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ankle_ocp.errors import BadInput
from ankle_ocp.state import state_dir
from hil.base import BOUNDS_MARGIN_DEG, Rig, RigError, Telemetry, bounds_for
from hil.executor import rig_clock
from hil.stream import quiet_gc

STATE_FORMAT = "ankle-ocp rig zero state 1"
#: the reading may differ from the last pose the host saw by this much (ψ, θ, φ; deg): just over
#: one gimbal count (0.25 deg, the servo rests within a count); the passive platform a few counts
POSE_TOL_DEG = (0.3, 0.3, 0.5)
#: ``home`` zeros only where the pose the host can vouch for is this close to neutral (ψ, θ, φ; deg)
NEUTRAL_TOL_DEG = (0.5, 0.5, 1.0)
#: ``home --jog``: at most this far per axis and call (deg), at this speed (deg/s)
JOG_MAX_DEG = 15.0
JOG_SPEED_DPS = 5.0
JOG_DT_S = 0.05
#: after a jog the servo holds the target until the gimbal counts stay put for 0.2 s, at most this long (s)
SETTLE_MAX_S = 3.0
#: the last pose is trusted only if the host saw telemetry this recently when it stored it (s)
FRESH_S = 1.0
NAMES = ("psi", "theta", "phi")


class NotHomed(BadInput):
    """The rig's zero cannot be vouched for (exit code 2): run ``ankle-ocp home`` first."""


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


class ZeroStore:
    """The host's state per rig id: one JSON file ``rig-<id>.json`` in ``root``, replaced whole."""

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = Path(root) if root is not None else state_dir()

    def path(self, rig_id: str) -> Path:
        return self.root / f"rig-{re.sub(r'[^A-Za-z0-9._-]+', '_', rig_id)}.json"

    def load(self, rig_id: str) -> dict | None:
        p = self.path(rig_id)
        if not p.is_file():
            return None
        try:
            s = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise BadInput(f"unreadable rig state ({exc.__class__.__name__}); delete it and run `ankle-ocp home`",
                           file=str(p)) from None
        if not isinstance(s, dict) or s.get("format") != STATE_FORMAT or not isinstance(s.get("last"), dict):
            raise BadInput(f"not a rig state file ({STATE_FORMAT!r}); delete it and run `ankle-ocp home`", file=str(p))
        return s

    def save(self, rig_id: str, state: dict) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        p = self.path(rig_id)
        fd, tmp = tempfile.mkstemp(prefix=p.name, suffix=".tmp", dir=self.root)
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(state, f, indent=1)
                f.write("\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


@dataclass(frozen=True)
class Assessment:
    """What the host can say about the rig's counts at a connection."""

    trusted: bool                           #: the counts are in the frame of the confirmed zero, unmoved
    estimate: tuple[float, float, float] | None   #: the pose in the confirmed zero's frame, if known
    reason: str | None                      #: why not trusted (one phrase)
    continuous: bool                        #: no reset and no other session since the host's last record


def _reading(tm: Telemetry) -> np.ndarray:
    return np.array([tm.psi_deg, tm.theta_deg, tm.phi_deg], float)


def _fmt(p) -> str:
    return ", ".join(f"{n} {float(x):.2f}" for n, x in zip(NAMES, p)) + " deg"


def assess(state: dict | None, session: int, millis: int, zeroed: bool, reading: Sequence[float]) -> Assessment:
    """Compare a connection (the firmware's session number, uptime in ms, zeroed flag, and the
    reading ψ, θ, φ) with the host's state for the rig. Pure: the rules in one place."""
    r = np.asarray(reading, float)
    if state is None:
        return Assessment(False, None, "this host has no confirmed zero of the rig", False)
    last = state["last"]
    l_pose = None if last.get("pose_deg") is None else np.asarray(last["pose_deg"], float)
    l_counts = np.asarray(last["counts_deg"], float)
    restarted = (session <= int(last["session"]) or millis < int(last["millis"])
                 or (bool(last.get("zeroed")) and not zeroed))
    if restarted:
        # the counts restarted at 0 where the rig stood; if ours is the first session since, nothing
        # drove it after the reset, and the worm gears held it where the host saw it last
        est = l_pose + r if (l_pose is not None and session == 1 and not zeroed) else None
        return Assessment(False, None if est is None else tuple(est),
                          "the board was reset since (its counts restarted)", False)
    if session > int(last["session"]) + 1:
        return Assessment(False, None, f"another program had {session - int(last['session']) - 1} session(s) on "
                                       "the rig since this host's last one (it may have moved or re-zeroed it)", False)
    est = None if l_pose is None else l_pose + (r - l_counts)
    if not state.get("confirmed"):
        return Assessment(False, None if est is None else tuple(est), state.get("note") or "not homed", True)
    d = np.abs(r - l_counts)
    if np.any(d > np.asarray(POSE_TOL_DEG)):
        i = int(np.argmax(d - np.asarray(POSE_TOL_DEG)))
        return Assessment(False, None, f"it reads {_fmt(r)}, but this host saw {_fmt(l_counts)} last "
                                       f"({NAMES[i]} moved {d[i]:.2f} deg since)", True)
    return Assessment(True, tuple(est), None, True)


def _connection(rig: Rig) -> tuple[int, Telemetry]:
    """A new session on ``rig`` (connect, or a new HELLO on an open link) and a fresh reading."""
    if rig.info is None:
        rig.connect()
    else:
        rig.handshake()
    return int(getattr(rig.info, "session", 0)), rig.next_telemetry(timeout_s=1.0)


def _record(store: ZeroStore, rig_id: str, rig: Rig, session: int, tm: Telemetry, pose, confirmed: bool,
            by: str, note: str | None = None, zero: dict | None = None, prev: dict | None = None) -> dict:
    state = {"format": STATE_FORMAT, "rig_id": rig_id,
             "backend": getattr(rig.info, "backend", "") if rig.info else (prev or {}).get("backend", ""),
             "confirmed": bool(confirmed), "note": None if confirmed else note,
             "zero": zero if zero is not None else (prev or {}).get("zero"),
             "last": {"at": _now(), "by": by, "session": int(session), "millis": int(round(tm.t_s * 1000)),
                      "zeroed": bool(tm.zeroed), "counts_deg": [round(float(x), 4) for x in _reading(tm)],
                      "pose_deg": None if pose is None else [round(float(x), 4) for x in pose]}}
    store.save(rig_id, state)
    return state


@dataclass
class ZeroGuard:
    """The result of :func:`check_zero`: call :meth:`record` once the motion is over."""

    store: ZeroStore
    rig_id: str
    session: int
    by: str

    def record(self, rig: Rig) -> None:
        """Store the last pose the rig reported (the motion is over; the rig may be closed). A
        reading older than :data:`FRESH_S` leaves the zero unconfirmed: the host lost sight of it."""
        try:
            tm = rig.telemetry(timeout_s=0.1)
        except RigError:
            tm = None
        prev = self.store.load(self.rig_id)
        if tm is None:
            if prev is not None:
                prev.update(confirmed=False, note=f"no telemetry at the end of {self.by}")
                self.store.save(self.rig_id, prev)
            return
        fresh = rig_clock(rig).now() - tm.host_time_s <= FRESH_S
        note = (None if fresh and tm.zeroed else f"the host lost sight of the rig at the end of {self.by}" if not fresh
                else f"the board was reset during {self.by} (its zeroed flag cleared)")
        _record(self.store, self.rig_id, rig, self.session, tm, _reading(tm), note is None, self.by, note=note, prev=prev)


def check_zero(rig: Rig, store: ZeroStore, rig_id: str, by: str, hint: str = "run `ankle-ocp home` first") -> ZeroGuard:
    """Before ``run``/``acquire`` moves anything: a new session on ``rig`` and the zero checked
    against the host's state (see the module docstring). Raises :class:`NotHomed` (exit 2, one line
    saying what to do: ``hint``) and records the refusal, so that the next ``home`` knows this session was ours."""
    state = store.load(rig_id)
    session, tm = _connection(rig)
    a = assess(state, session, int(round(tm.t_s * 1000)), tm.zeroed, _reading(tm))
    if not a.trusted:
        if state is not None:
            _record(store, rig_id, rig, session, tm, a.estimate, False, by, note=a.reason, prev=state)
        raise NotHomed(f"rig {rig_id}: {a.reason}; the encoder zero cannot be vouched for: {hint} "
                       "(nothing was moved)")
    return ZeroGuard(store, rig_id, session, by)


@dataclass(frozen=True)
class HomeResult:
    rig_id: str
    reading_deg: tuple[float, float, float]       #: just before ZERO
    estimate_deg: tuple[float, float, float] | None   #: the host's estimate of it in the last zero's frame
    jogged_deg: tuple[float, float] | None
    lines: tuple[str, ...]


def _jog(rig: Rig, tm: Telemetry, d: Sequence[float]) -> Telemetry:
    """Move the gimbals slowly by ``d`` (ψ, θ deg) from the reading ``tm``, then motors off."""
    target = (tm.psi_deg + float(d[0]), tm.theta_deg + float(d[1]))
    if tm.fault:
        with rig.homing():
            rig.clear_fault()
    rig.set_bounds(*bounds_for([[tm.psi_deg, tm.theta_deg], list(target)], BOUNDS_MARGIN_DEG,
                               clip=getattr(rig.info, "limit_deg", None)))
    with quiet_gc():                               # H46: no full collection past the watchdog mid-jog
        rig.enable()
        try:
            # 20 Hz setpoints, each ramped over two periods: a lost or late frame only holds the
            # command, and the next step stays far inside the firmware's velocity limit
            clock = rig_clock(rig)
            start = np.array([tm.psi_deg, tm.theta_deg])
            n = max(1, int(np.ceil(np.max(np.abs(np.subtract(target, start))) / (JOG_SPEED_DPS * JOG_DT_S))))
            t0 = clock.now()
            for k in range(1, n + 1):
                clock.sleep_until(t0 + k * JOG_DT_S)
                p = start + (np.asarray(target) - start) * (k / n)
                rig.send_setpoint(float(p[0]), float(p[1]), 2 * JOG_DT_S)
            steady, last = 0, None
            for _ in range(int(SETTLE_MAX_S * 100)):       # held by the servo until the counts stay put
                rig.heartbeat()
                tm = rig.next_telemetry(timeout_s=1.0)
                steady = steady + 1 if tm.counts[:2] == last else 0
                last = tm.counts[:2]
                if steady >= 20:
                    break
        finally:
            rig.disable()
    return rig.next_telemetry(timeout_s=1.0)


def home(rig: Rig, store: ZeroStore, rig_id: str, confirm: Callable[[str], bool], *,
         jog: Sequence[float] | None = None, forget: bool = False, hint: str = "ankle-ocp home",
         echo: Callable[[str], None] | None = print) -> HomeResult:
    """The homing procedure on ``rig`` (connected or not; left connected for the caller to close).

    1. a new session; show the reading and what the host knows (:func:`assess`);
    2. ``jog`` (ψ, θ deg, each at most :data:`JOG_MAX_DEG`): move the gimbals that far, slowly;
    3. refuse (:class:`NotHomed`) where the pose the host can vouch for is not neutral within
       :data:`NEUTRAL_TOL_DEG` (φ included), saying which jog brings it back; ``forget`` drops the
       host's last pose (nothing then vouches for the pose but the operator);
       (``hint``: the command to repeat, given with that ``--jog``);
    4. ``confirm(text)`` -- the operator, foot strapped, confirms neutral (False: nothing is zeroed);
    5. ZERO inside the firmware's homing state (a latched fault cleared there first), the reading
       checked to be 0 with the "zeroed" flag set, and the confirmed zero recorded."""
    say = echo or (lambda s: None)
    lines: list[str] = []

    def out(s: str) -> None:
        lines.append(s)
        say(s)

    if jog is not None:
        if len(jog) != 2 or not all(np.isfinite(jog)) or max(abs(float(x)) for x in jog) > JOG_MAX_DEG:
            raise BadInput(f"expected DPSI,DTHETA in degrees, each within +-{JOG_MAX_DEG:g}, got {jog!r}", where="--jog")
    state = None if forget else store.load(rig_id)
    prev = store.load(rig_id) if forget else state
    session, tm = _connection(rig)
    a = assess(state, session, int(round(tm.t_s * 1000)), tm.zeroed, _reading(tm))
    est = None if a.estimate is None else np.asarray(a.estimate, float)
    out(f"rig {rig_id} reads {_fmt(_reading(tm))}" + (f"; faults latched: {', '.join(tm.fault_names)}" if tm.fault else ""))
    if a.trusted:
        out("the counts are in the frame of the zero confirmed " + str((state.get("zero") or {}).get("at", "?")))
    elif est is not None:
        out(f"{a.reason}; from the pose this host saw last, the rig stands at {_fmt(est)} from the confirmed neutral")
    else:
        out(("the host's last pose of the rig was dropped (--forget)" if forget else a.reason)
            + ": nothing but your confirmation vouches for the pose")
    if jog is not None:
        before = _reading(tm)
        tm = _jog(rig, tm, jog)
        session, tm = _connection(rig)                  # ZERO needs a session without bounds
        moved = _reading(tm) - before
        if est is not None:
            est = est + moved
        out(f"jogged by psi {moved[0]:+.2f}, theta {moved[1]:+.2f} deg; now reads {_fmt(_reading(tm))}")
    if est is not None:
        over = np.abs(est) - np.asarray(NEUTRAL_TOL_DEG)
        if np.any(over > 0):
            _record(store, rig_id, rig, session, tm, est, False, "home", note="not at neutral when homing", prev=prev)
            tol = ", ".join(f"{n} +-{t:g}" for n, t in zip(NAMES, NEUTRAL_TOL_DEG))
            jog_hint = f" --jog {-est[0]:.2f},{-est[1]:.2f}"
            raise NotHomed(f"rig {rig_id} stands at {_fmt(est)} from the confirmed neutral, not at neutral ({tol} deg); "
                           f"nothing was zeroed: bring it back first: {hint}{jog_hint}")
    text = (f"rig {rig_id} reads {_fmt(_reading(tm))}. With the foot strapped, check neutral: sole flat on the "
            "platform, shank perpendicular to it, foot pointing straight ahead (no dorsi/plantar flexion, no "
            "inversion/eversion, no turn). Zero the rig here?")
    if not confirm(text):
        _record(store, rig_id, rig, session, tm, est, False, "home", note="the operator did not confirm neutral", prev=prev)
        raise NotHomed(f"rig {rig_id}: neutral not confirmed; nothing was zeroed", where="home")
    rig.disable()
    with rig.homing():                                  # ZERO / CLEAR_FAULT only in the homing state
        if tm.fault:
            rig.clear_fault()
        rig.zero()
    after = rig.next_telemetry(timeout_s=1.0)
    if np.any(np.abs(_reading(after)) > 1e-9) or not after.zeroed or after.fault:
        raise RigError(f"rig {rig_id}: after ZERO it reads {_fmt(_reading(after))} (zeroed flag {after.zeroed}, "
                       f"faults {after.fault_names}); not homed")
    zero = {"at": _now(), "session": session, "by": "ankle-ocp home (operator confirmed neutral)",
            "before_deg": [round(float(x), 4) for x in _reading(tm)]}
    _record(store, rig_id, rig, session, after, (0.0, 0.0, 0.0), True, "home", zero=zero, prev=prev)
    out(f"homed: rig {rig_id} zeroed at the confirmed neutral; state in {store.path(rig_id)}")
    return HomeResult(rig_id, tuple(_reading(tm)), None if est is None else tuple(est),
                      None if jog is None else (float(jog[0]), float(jog[1])), tuple(lines))


@contextlib.contextmanager
def zero_checked(rig: Rig, store: ZeroStore, rig_id: str, by: str, *,
                 home_first: Callable[[str], bool] | None = None, forget: bool = False,
                 hint: str = "run `ankle-ocp home` first", home_hint: str = "ankle-ocp home",
                 echo: Callable[[str], None] | None = print):
    """``with zero_checked(rig, store, rig_id, "run"): run_plan(rig, ..., zero=False)``: the one
    check before the motion (:func:`check_zero`; after :func:`home` in the same connection when
    ``home_first`` is the operator's confirmation, ``forget`` and ``home_hint`` as there) and the one record after it,
    however it ends.
    The rig is closed on the way out (and on a refusal, before anything moved)."""
    try:
        if home_first is not None:
            home(rig, store, rig_id, home_first, forget=forget, hint=home_hint, echo=echo)
        guard = check_zero(rig, store, rig_id, by, hint)
    except BaseException:
        rig.close()
        raise
    try:
        yield guard
    finally:
        try:
            guard.record(rig)
        finally:
            rig.close()
