"""Improved method ``timed``: waiting positions chosen, and timed, by the expected cost.

Measured loss of method 2 and ``lookahead`` (``cospace bench apps --charts``): every hand-over of
a shared area costs an arm a waiting-position (WP) move of its own (0.3 s command overhead plus
1 s of extra acceleration and braking at 100 mm/s), taken at the first moment the arm is blocked,
when the other arm's reservation is largest, so the WP lies far back and the rest of the
approach after the wait is long.  On ``crossing`` and Table 3 a WP taken while the other arm
stood between two of its commands parked on elements of the other arm's next motion: a deadlock
and a step-aside (D) each time.

What this method changes (every rule of method 2 is kept: the whole sweep of a released motion
is reserved first, elements are freed only from feedback or completion, deadlocks are broken
by a step-aside as the last resort):

- *Forecast*: from each other arm's motion in flight (its progress and the trapezoid timing,
  :func:`cospace.server.core.trapezoid.move_duration`) and its next queued commands, the expected
  time (s) each element it holds will be freed.  Only used to *choose*; an element is still used
  only once the reservation table says it is free.
- *WP by cost*: for the blocked head motion the arm compares waiting where it stands (expected
  arrival: the time the whole path is free plus the whole motion) with every WP sample ``w`` up
  to method 2's WP (expected arrival: the later of reaching ``w`` and the rest of the path being
  free, plus the rest of the motion; each motion costs the controller's command overhead), and
  goes to the WP only if it is expected to arrive earlier by more than :data:`MIN_GAIN_S`.
  Re-evaluated at every dispatch, so a WP may be taken later, closer, once the other arm has
  freed more; once per command, as in method 2.
- *WP off the other arms' way*: a WP must not rest on elements any other arm (not only one
  served earlier, as in ``lookahead``) needs for its next ``horizon`` motions.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import Dwell, Gripper, PtpMove, TaskEnd
from cospace.server.core import intsets
from cospace.server.core.methods.base import Decision
from cospace.server.core.methods.lookahead import Lookahead
from cospace.server.core.paths import PathSweep
from cospace.server.core.trapezoid import move_duration

if TYPE_CHECKING:
    from cospace.server.core.planner import ArmRecord

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

MIN_GAIN_S = 0.2
"""Expected gain (s) a WP must bring over waiting where the arm stands."""
FORECAST_COMMANDS = 4
"""Queued commands of another arm looked at when forecasting when its elements are freed."""
FEEDBACK_LAG_S = 0.05
"""Expected delay (s) between an arm passing a segment and the planner freeing its elements
(one feedback period of the paper cell)."""


def time_at_fraction(length: float, frac: float, max_speed: float, accel_time: float) -> float:
    """Time (s) a trapezoidal move of ``length`` (m) takes to cover ``frac`` (0..1) of it."""
    if length <= 0.0:
        return 0.0
    accel = max_speed / accel_time
    t_a = min(accel_time, math.sqrt(length / accel))
    v_p = accel * t_a
    total = 2.0 * t_a + (length - v_p * t_a) / v_p
    d = min(max(frac, 0.0), 1.0) * length
    ramp = 0.5 * accel * t_a * t_a
    if d <= ramp:
        return math.sqrt(2.0 * d / accel)
    if d <= length - ramp:
        return t_a + (d - ramp) / v_p
    return total - math.sqrt(max(0.0, 2.0 * (length - d) / accel))


class Timed(Lookahead):
    """Method 2 with WPs chosen and timed by expected arrival (see module docstring).

    Args:
        horizon: queued motions of each other arm whose elements a WP must not rest on.
        min_gain_s: expected gain (s) a WP must bring over waiting in place.
    """

    name = "timed"

    def __init__(
        self, horizon: int = 2, idle_grace_s: float = 0.1, min_gain_s: float = MIN_GAIN_S
    ) -> None:
        super().__init__(horizon=horizon, idle_grace_s=idle_grace_s)
        self.min_gain_s = min_gain_s
        self._seen: dict[int, tuple[str, float]] = {}
        """Per arm: id of the command in flight and when the method first saw it (s)."""

    # ----------------------------------------------------------------- timing
    def motion_time(self, sweep: PathSweep, a: int = 0, b: int | None = None) -> float:
        """Expected duration (s) of a motion along samples ``a`` .. ``b`` of ``sweep``."""
        t = self.planner.timing
        b = sweep.segments if b is None else b
        frac = float(sweep.s[b] - sweep.s[a])
        dist = sweep.length * frac
        return t.command_overhead_s + move_duration(dist, t.max_speed_mm_s * 1e-3, t.accel_time_s)

    def _elapsed(self, other: ArmRecord, now: float) -> float:
        """Expected time (s) since ``other``'s command in flight was released."""
        assert other.inflight is not None
        seen = self._seen.get(other.index)
        t = self.planner.timing
        sw = other.inflight_sweep
        by_progress = 0.0
        if sw is not None and other.progress > 0:
            by_progress = t.command_overhead_s + time_at_fraction(
                sw.length, float(sw.s[other.progress]), t.max_speed_mm_s * 1e-3, t.accel_time_s
            )
        if seen is not None and seen[0] == other.inflight.id:
            return max(now - seen[1], by_progress)
        return by_progress

    def _sync(self, now: float) -> None:
        for r in self.planner.arms:
            if r.inflight is not None:
                seen = self._seen.get(r.index)
                if seen is None or seen[0] != r.inflight.id:
                    self._seen[r.index] = (r.inflight.id, now)

    def free_times(self, other: ArmRecord, elements: IntArray, now: float) -> FloatArray:
        """Expected time (s) each of ``elements`` (held by ``other``) is freed; inf: not soon."""
        p = self.planner
        t = p.timing
        vmax = t.max_speed_mm_s * 1e-3
        out = np.full(len(elements), now + FEEDBACK_LAG_S)
        if other.q is None:
            return np.full(len(elements), math.inf)
        clock = now
        q = other.q
        phases: list[tuple[PathSweep, float]] = []
        if other.inflight is not None:
            start = now - self._elapsed(other, now)
            if other.inflight_sweep is not None:
                phases.append((other.inflight_sweep, start))
                q = other.inflight_sweep.q[-1]
                clock = start + self.motion_time(other.inflight_sweep)
            else:
                dur = getattr(other.inflight, "duration", 0.0)
                clock = max(now, start + t.command_overhead_s + float(dur))
        elif other.state != "IDLE" or other.queue:
            clock = now
        count = 0
        for cmd, _t in other.queue:
            if count >= FORECAST_COMMANDS:
                break
            if other.inflight is not None and cmd.id == other.inflight_for:
                continue
            count += 1
            if isinstance(cmd, Gripper | Dwell):
                clock += t.command_overhead_s + cmd.duration
            elif isinstance(cmd, TaskEnd):
                continue
            elif isinstance(cmd, PtpMove):
                sw = self._predicted(other.index, cmd, q)
                if sw is None:
                    break
                phases.append((sw, clock))
                clock += self.motion_time(sw)
                q = sw.q[-1]
        final_rest = p.cell.occupancy(other.index, q)
        for sw, start in phases:
            idx = np.searchsorted(sw.elements, elements)
            idx = np.minimum(idx, max(len(sw.elements) - 1, 0))
            hit = (
                sw.elements[idx] == elements
                if len(sw.elements)
                else np.zeros(len(elements), dtype=bool)
            )
            for j in np.flatnonzero(hit):
                last = int(sw.last_segment[idx[j]])
                frac = float(sw.s[min(last + 1, sw.segments)])
                when = (
                    start
                    + t.command_overhead_s
                    + time_at_fraction(sw.length, frac, vmax, t.accel_time_s)
                    + FEEDBACK_LAG_S
                )
                out[j] = max(out[j], when)
        out[intsets.member(elements, final_rest)] = math.inf
        return out

    def _expected_free(self, rec: ArmRecord, elements: IntArray, now: float) -> float:
        """Expected time (s) every one of ``elements`` is free for ``rec``."""
        p = self.planner
        if elements.size == 0:
            return now
        owner = p.table.owner[elements]
        worst = now
        for b in intsets.unique(owner[(owner >= 0) & (owner != rec.index)]):
            mine = elements[owner == b]
            worst = max(worst, float(np.max(self.free_times(p.arms[int(b)], mine, now))))
        return worst

    # ----------------------------------------------------------------- WP rule
    def all_upcoming_needs(self, rec: ArmRecord) -> IntArray:
        """Elements any other arm needs for its current and next ``horizon`` motions."""
        p = self.planner
        need: list[IntArray] = []
        for other in p.arms:
            if other.index == rec.index or other.q is None:
                continue
            need.extend(self.needs_of(other))
        return intsets.unique(np.concatenate(need)) if need else np.empty(0, dtype=np.int64)

    def decide(
        self, rec: ArmRecord, head: PtpMove, sweep: PathSweep | None, now: float
    ) -> Decision:
        """Go if free; else the WP with the earliest expected arrival, if it beats waiting."""
        self._sync(now)
        return super().decide(rec, head, sweep, now)

    def pick_waiting_position(
        self,
        rec: ArmRecord,
        sweep: PathSweep,
        blocked: npt.NDArray[np.bool_],
        candidates: range,
        now: float,
    ) -> int | None:
        """The candidate WP with the earliest expected arrival at the target, kept off what
        other arms need next; None when none exists or none beats waiting where the arm stands
        by :attr:`min_gain_s`."""
        p = self.planner
        table = p.table
        blocked_el = sweep.elements[blocked]
        blocked_last = sweep.last_segment[blocked]
        free_at = np.empty(len(blocked_el))
        owner = table.owner[blocked_el]
        for b in intsets.unique(owner):
            m = owner == b
            free_at[m] = self.free_times(p.arms[int(b)], blocked_el[m], now)
        t_all = float(np.max(free_at))
        arrive_wait = max(now, t_all) + self.motion_time(sweep)
        avoid = self.all_upcoming_needs(rec)
        best: tuple[float, int] | None = None
        for w in candidates:
            rest = p.cell.occupancy(rec.index, sweep.q[w])
            if intsets.intersects(rest, avoid):
                continue
            rem = blocked_last >= w
            t_rem = float(np.max(free_at[rem])) if np.any(rem) else now
            arrive = max(now + self.motion_time(sweep, 0, w), t_rem) + self.motion_time(sweep, w)
            if best is None or arrive < best[0] - 1e-9:
                best = (arrive, w)
        if best is None:
            return None
        if math.isfinite(arrive_wait) and best[0] > arrive_wait - self.min_gain_s:
            return None
        return best[1]
