"""The live view's telemetry path: from the control loop's thread to every browser, never back.

The loop calls :meth:`Fanout.observe` with each tick's :class:`hil.stream.TickRow`; it only puts
the row into a bounded queue and drops it when the queue is full (counted), so a slow or absent
browser can never make the loop wait. An asyncio task (:meth:`Fanout.pump`) drains that queue
every :data:`SEND_PERIOD_S` and hands the batch to each viewer's own bounded queue (a viewer that
cannot keep up loses its oldest batches, not the loop's time).
"""
from __future__ import annotations

import asyncio
import math
import queue
import threading
from dataclasses import asdict

from hil.stream import TickRow

#: rows buffered between the loop and the pump (10 s at 100 Hz)
ROW_QUEUE = 1000
#: batches buffered per viewer (about 2 s)
VIEWER_QUEUE = 40
SEND_PERIOD_S = 0.05


def row_dict(row: TickRow) -> dict:
    """A TickRow as JSON-ready numbers (NaN → None)."""
    d = asdict(row)
    for k, v in d.items():
        if isinstance(v, float):
            d[k] = round(v, 4) if math.isfinite(v) else None
    d["fault_names"] = list(row.fault_names)
    return d


class Viewer:
    """One browser's WebSocket: a bounded queue of messages, oldest dropped when full."""

    def __init__(self, maxsize: int = VIEWER_QUEUE, session=None, tab: str = ""):
        self.session, self.tab = session, tab      #: whose page it is (the state it is sent depends on it)
        self.queue: asyncio.Queue = asyncio.Queue(maxsize)
        self.dropped = 0

    def offer(self, message: dict) -> None:
        while True:
            try:
                self.queue.put_nowait(message)
                return
            except asyncio.QueueFull:
                try:
                    self.queue.get_nowait()
                    self.dropped += 1
                except asyncio.QueueEmpty:
                    pass


class Fanout:
    """Rows from the loop thread to the viewers (see the module docstring)."""

    def __init__(self, maxsize: int = ROW_QUEUE):
        self.rows: queue.Queue[TickRow] = queue.Queue(maxsize)
        self.viewers: set[Viewer] = set()
        self.dropped = 0
        self.observed = 0
        self._lock = threading.Lock()

    def observe(self, row: TickRow) -> None:
        """The loop's observer: never blocks, never raises."""
        self.observed += 1
        try:
            self.rows.put_nowait(row)
        except queue.Full:
            self.dropped += 1

    def drain(self) -> list[TickRow]:
        out = []
        while True:
            try:
                out.append(self.rows.get_nowait())
            except queue.Empty:
                return out

    def broadcast(self, message: dict) -> None:
        """To every viewer (from the event loop's thread)."""
        for v in list(self.viewers):
            v.offer(message)

    async def pump(self) -> None:
        """Forever: every SEND_PERIOD_S, the rows so far as one ``ticks`` message to each viewer."""
        while True:
            await asyncio.sleep(SEND_PERIOD_S)
            rows = self.drain()
            if rows and self.viewers:
                self.broadcast({"type": "ticks", "rows": [row_dict(r) for r in rows]})
