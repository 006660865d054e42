"""One lock for CasADi in a process.

CasADi counts the references of its symbolic objects without atomics, and a cached solver keeps its
working memory: two threads building or calling them at once corrupt the heap and the process dies
(the console's plan previews, two in flight: ``malloc(): unaligned tcache chunk detected``, and a
motion running in that process then ends at the firmware's watchdog, H55). Every entry point that
builds or calls CasADi holds :data:`CASADI_LOCK` (reentrant: they call each other). No motion loop
calls one: the rig's ticks never wait for it."""
from __future__ import annotations

import functools
import threading
from typing import Callable, TypeVar

CASADI_LOCK = threading.RLock()

F = TypeVar("F", bound=Callable)


def casadi_serial(fn: F) -> F:
    """``fn`` run holding :data:`CASADI_LOCK`."""
    @functools.wraps(fn)
    def serial(*args, **kwargs):
        with CASADI_LOCK:
            return fn(*args, **kwargs)
    return serial  # type: ignore[return-value]
