"""The daemon's own share of a hold, measured (wall clock, s).

The guarded method's safety rests on a declared hold latency: from the moment a hold becomes due
to the arm braking. Part of it is the daemon's: the input that made the hold due (a controller's
report or a planner tick) must be handled and the ``pause`` written to the controller's socket.
:class:`HoldTiming` measures that part on the running daemon — from the start of handling the
input to the ``pause`` handed to the socket — and the intervals between planner ticks, since the
guard's envelope assumes the next tick within ``network.tick_period_s``
(:meth:`cospace.server.core.methods.guarded.Guarded._envelope`): a loop that stalls past it
delays a hold by as much. Neither figure is a guess about the controller; the cell's declared
hold latency must cover them plus the link and the controller's own reaction.

The shell calls :meth:`input` when it starts handling a controller read, a tick or a client's
line, :meth:`released` after writing a motion and :meth:`pause_written` after writing a
``pause`` towards a controller, and :meth:`tick` at every tick; :meth:`summary` gives p50 /
p99 / max. At most :data:`KEPT` samples of each are kept (the newest).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

KEPT = 10_000
"""Samples kept per figure (the newest)."""
KINDS = ("report", "tick", "client")
"""What a hold can follow: a controller's report, a planner tick, a client's line (a pause an
application asked for, relayed)."""


class HoldTiming:
    """See the module docstring.  ``clock``: the wall clock (s)."""

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self._clock = clock
        self._kind = "tick"
        self._t_input = clock()
        self._t_tick: float | None = None
        self._released: set[str] = set()
        self.to_pause_s: dict[str, deque[float]] = {k: deque(maxlen=KEPT) for k in KINDS}
        """Per kind of input: wall s from its handling's start to a ``pause`` written, for a
        pause of a motion released earlier (the arm may be moving: the figure safety rests on)."""
        self.at_release_s: deque[float] = deque(maxlen=KEPT)
        """The same for a pause written together with its motion's release (an authority too
        short to start on: the arm has not begun that motion, so no time is at stake)."""
        self.tick_interval_s: deque[float] = deque(maxlen=KEPT)
        """Wall s between consecutive planner ticks."""

    def input(self, kind: str) -> None:
        """The shell starts handling an input of ``kind`` (one of :data:`KINDS`)."""
        self._kind = kind
        self._t_input = self._clock()
        self._released.clear()

    def released(self, arm: str) -> None:
        """A motion of ``arm`` was handed to its controller's socket during the current
        input (a ``pause`` of ``arm`` after it in the same input goes with its release)."""
        self._released.add(arm)

    def tick(self) -> None:
        """A planner tick starts (also an input of kind ``tick``)."""
        now = self._clock()
        if self._t_tick is not None:
            self.tick_interval_s.append(now - self._t_tick)
        self._t_tick = now
        self._kind = "tick"
        self._t_input = now
        self._released.clear()

    def pause_written(self, arm: str) -> None:
        """A ``pause`` of ``arm`` was handed to its controller's socket during the current
        input: counted with its release when ``arm``'s motion was released in this input too
        (:meth:`released`), else as a pause of a motion released earlier."""
        dt = self._clock() - self._t_input
        at_release = arm in self._released
        (self.at_release_s if at_release else self.to_pause_s[self._kind]).append(dt)

    def summary(self) -> dict[str, Any]:
        """``{"pauses": {kind: n, "at_release": n}, "input_to_pause_us": {kind: {p50, p99,
        max}}, "at_release_us": {...}, "tick_interval_ms": {p50, p99, max}}`` (figures only
        where there are samples)."""

        def st(v: deque[float], scale: float) -> dict[str, float]:
            a = np.asarray(v) * scale
            return {
                "p50": round(float(np.percentile(a, 50)), 1),
                "p99": round(float(np.percentile(a, 99)), 1),
                "max": round(float(a.max()), 1),
            }

        return {
            "pauses": {
                **{k: len(v) for k, v in self.to_pause_s.items()},
                "at_release": len(self.at_release_s),
            },
            "input_to_pause_us": {k: st(v, 1e6) for k, v in self.to_pause_s.items() if v},
            "at_release_us": st(self.at_release_s, 1e6) if self.at_release_s else {},
            "tick_interval_ms": st(self.tick_interval_s, 1e3) if self.tick_interval_s else {},
        }
