"""One hand on the rig: the lease a console page holds to control the rig, and its heartbeat.

A page (one browser tab: a page id given when the page was served, within a cookie session) takes
the lease; every other page watches read-only and sees who holds it since when. The holder's page
sends a heartbeat (:meth:`Lease.beat`); :meth:`Lease.silence_s` is how long it has been quiet, which
the dead-man rule compares with :data:`DEADMAN_S` while anything moves. A lease whose page has been
silent for :data:`LAPSE_S` while nothing moves lapses, so a closed tab does not keep the rig; a
page of the same browser session (the page reloaded) takes it over once the holder's heartbeat has
been silent for :data:`DEADMAN_S`, nothing moving.
"""
from __future__ import annotations

import datetime as dt
import threading
import time
from dataclasses import dataclass

#: the controlling page's heartbeat may be missing this long before the motion soft-stops (s)
DEADMAN_S = 0.5
#: a lease whose page has been silent this long, with nothing moving, is free again (s)
LAPSE_S = 5.0


class LeaseRefused(Exception):
    """Another page holds the lease."""


@dataclass(frozen=True)
class Holder:
    sid: str
    tab: str
    who: str                          #: what others are shown: "page 3f2a (127.0.0.1)"
    since: dt.datetime

    def public(self) -> dict:
        return {"who": self.who, "since": self.since.isoformat(timespec="seconds")}


class Lease:
    """The one controller of the rig (thread-safe; time from ``clock``, monotonic by default)."""

    def __init__(self, clock=time.monotonic):
        self._clock = clock
        self._lock = threading.Lock()
        self._holder: Holder | None = None
        self._beat = 0.0

    def _lapsed(self, moving: bool) -> bool:
        return self._holder is not None and not moving and self._clock() - self._beat > LAPSE_S

    def take(self, sid: str, tab: str, who: str, *, moving: bool = False) -> Holder:
        """The lease for page ``tab`` of session ``sid``: raises LeaseRefused while another page holds it."""
        with self._lock:
            if self._lapsed(moving):
                self._holder = None
            h = self._holder
            if (h is not None and h.sid == sid and h.tab != tab and not moving
                    and self._clock() - self._beat > DEADMAN_S):
                h = self._holder = None                   # the same browser's reloaded page: its old page is gone
            if h is not None and (h.sid, h.tab) != (sid, tab):
                raise LeaseRefused(f"the rig is controlled by {h.who} since {h.since:%H:%M:%S}")
            if h is None:
                h = self._holder = Holder(sid, tab, who, dt.datetime.now().astimezone())
            self._beat = self._clock()
            return h

    def release(self, sid: str, tab: str) -> bool:
        with self._lock:
            if self._holder is not None and (self._holder.sid, self._holder.tab) == (sid, tab):
                self._holder = None
                return True
            return False

    def holds(self, sid: str, tab: str, *, moving: bool = False) -> bool:
        with self._lock:
            if self._lapsed(moving):
                self._holder = None
            return self._holder is not None and (self._holder.sid, self._holder.tab) == (sid, tab)

    def beat(self, sid: str, tab: str) -> bool:
        """A heartbeat from page ``tab``: counts only from the holder."""
        with self._lock:
            if self._holder is not None and (self._holder.sid, self._holder.tab) == (sid, tab):
                self._beat = self._clock()
                return True
            return False

    def silence_s(self) -> float:
        """Seconds since the holder's last heartbeat (inf with no holder)."""
        with self._lock:
            return float("inf") if self._holder is None else self._clock() - self._beat

    def holder(self, *, moving: bool = False) -> Holder | None:
        with self._lock:
            if self._lapsed(moving):
                self._holder = None
            return self._holder
