"""Observers' lines, handed to the daemon core by one task, a bounded slice of work per loop turn.

Motion first: an application's command or a controller's report that arrives while observers
stream queries must not wait behind them. Each observer connection would otherwise handle its
own lines in its own task, and in a loop turn where seven observers' queries are ready, an
application's line read in that turn waits for all seven (measured: about 0.4 ms median with
seven observers querying as fast as they are answered, `cospace bench latency`).

So observer connections do not call the core themselves: they queue what they read here, and
one task hands the lines to the core, round robin over the connections (one line of each in
turn), until :data:`OBSERVER_SLICE_S` of wall time is spent, then yields the loop. An
application's line, a controller's report or a timer then waits for at most one slice of
observer work, whatever the number of observers and however fast they ask. When nothing else
is ready the loop comes straight back, so observers lose little throughput.

A connection queues one read (at most one 64 KiB chunk) at a time and waits until its lines are
handled before it reads again, so a flooding observer is slowed down by its own queue and holds
no more memory than one chunk.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from cospace.protocol.errors import LineTooLong

log = logging.getLogger("cospace.session")

OBSERVER_SLICE_S = 0.0001
"""Wall seconds of observer lines handed to the core per loop turn, at most (plus the one line
in hand when it runs out): 0.1 ms, one or two queries (a ``getFeedbackPosJoint`` costs the core
about 70 µs on the development machine).  Measured there against 0.2 ms, three runs each: relay
p99 0.83–0.99 ms against 0.95–2.26 ms, for about 10 % fewer observer answers."""

Item = bytes | LineTooLong
Handler = Callable[[Item], bool]
"""Hands one item of a connection to the core; returns False once the connection is closed (the
rest of its items are dropped)."""


@dataclass
class _Batch:
    items: deque[Item]
    handle: Handler
    done: asyncio.Future[None]


class ObserverQueue:
    """The observers' lines of one daemon (see the module docstring).  ``slice_s``: wall
    seconds of work per loop turn; ``clock``: the wall clock it is measured on (s)."""

    def __init__(
        self,
        slice_s: float = OBSERVER_SLICE_S,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.slice_s = slice_s
        self._clock = clock
        self._ring: deque[_Batch] = deque()
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self.turns = 0
        """Loop turns the queue has worked in (for tests and metrics)."""

    def __len__(self) -> int:
        """Connections with lines waiting."""
        return len(self._ring)

    async def handle(self, items: Sequence[Item], handle: Handler) -> None:
        """Queue one read's ``items`` of a connection and return once each was handed to
        ``handle`` (or dropped because the connection closed)."""
        if not items:
            return
        loop = asyncio.get_running_loop()
        if self._task is None or self._task.done():
            self._wake = asyncio.Event()
            self._task = loop.create_task(self._run(), name="observer-lines")
        batch = _Batch(deque(items), handle, loop.create_future())
        self._ring.append(batch)
        assert self._wake is not None
        self._wake.set()
        try:
            await asyncio.shield(batch.done)
        except asyncio.CancelledError:
            batch.items.clear()  # the connection's task is gone: drop what it queued
            raise

    async def close(self) -> None:
        """Stop the task; connections still waiting are released with their lines dropped."""
        for batch in self._ring:
            if not batch.done.done():
                batch.done.set_result(None)
        self._ring.clear()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _run(self) -> None:
        assert self._wake is not None
        wake = self._wake
        while True:
            if not self._ring:
                wake.clear()
                await wake.wait()
                continue
            self.work_one_turn()
            # two turns: the first lets the callbacks of the reads that became ready during
            # the slice (an application's line, a controller's report) run before the next one
            await asyncio.sleep(0)
            await asyncio.sleep(0)

    def work_one_turn(self) -> None:
        """Hand lines to the core, one per connection in turn, until the slice is spent or no
        line is left."""
        self.turns += 1
        t_end = self._clock() + self.slice_s
        ring = self._ring
        while ring:
            batch = ring.popleft()
            if batch.items:
                item = batch.items.popleft()
                try:
                    going_on = batch.handle(item)
                except Exception:  # never let one connection's line stop every observer's
                    log.exception("observer line failed: the rest of its read is dropped")
                    going_on = False
                if not going_on:
                    batch.items.clear()
            if batch.items:
                ring.append(batch)
            elif not batch.done.done():
                batch.done.set_result(None)
            if self._clock() >= t_end:
                return
