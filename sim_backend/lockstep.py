"""Lockstep (virtual-time) simulation of a whole cell: every arm's emulated controller, the
ground-truth MuJoCo scene and the feedback link, advanced together one sampling period at a
time.  Deterministic: the same inputs give the same events, every run, at any speed.

Time: sampling instants ``t_k = k * dt`` (``dt`` = ``timing.sampling_period_s``, 10 ms for the
paper's cell), starting with ``k = 0`` at ``t = 0``.  At each instant, in this order:

1. every controller (in cell order) takes in the commands that have arrived and sets its q;
2. the scene takes every arm's q; the ground truth records collisions (an *episode* starts when
   a pair of arms that was not touching at the previous instant touches; a
   :class:`~cospace.sim_backend.sim_events.CollisionEvent` is emitted then) and the minimum
   clearance;
3. every ``timing.feedback_period_s`` (an integer number of sampling periods), each arm's q is
   measured and put on the feedback link, which delivers it ``feedback_delay_s`` later (plus
   the faults of :class:`FeedbackFaults`).

``advance(until)`` runs every instant up to ``until`` and returns every event whose time is at
or before ``until`` (and after the previous call's ``until``), sorted by time; among equal
times, in the order they arose (controller events before the feedback of the same instant).

Units: m, rad, s.  Frames: W (workspace).
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import ControllerCommand
from cospace.robots.cell import CellConfig
from cospace.sim_backend.controller import MOTION_QUEUE_LIMIT, EmulatedController, PathDeviation
from cospace.sim_backend.scene import DEFAULT_DISTMAX, CellScene, Contact
from cospace.sim_backend.sim_events import CollisionEvent, Feedback, SimEvent

FloatArray = npt.NDArray[np.float64]

_EPS = 1e-9


def _time_seq(e: tuple[float, int, SimEvent]) -> tuple[float, int]:
    return e[0], e[1]


@dataclass(frozen=True)
class FeedbackFaults:
    """Faults injected on the feedback link, drawn from a generator seeded with ``seed``.

    - ``jitter_s``: extra delay, uniform in [0, ``jitter_s``] s per message; a jitter larger
      than the feedback period reorders messages.
    - ``drop_fraction``: probability that a message is lost.
    - ``duplicate_fraction``: probability that a delivered message is delivered a second time,
      with its own jitter.
    - ``freeze``: ``(arm, t_from, t_to)`` intervals (s) during which that arm's reported q
      stays what it was at the first measurement of the interval (a stuck encoder/link).
    """

    jitter_s: float = 0.0
    drop_fraction: float = 0.0
    duplicate_fraction: float = 0.0
    freeze: tuple[tuple[str, float, float], ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        if self.jitter_s < 0.0:
            raise ValueError("jitter_s must be non-negative (s)")
        for name in ("drop_fraction", "duplicate_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1] (got {v})")


@dataclass
class SimStats:
    """What a lockstep run measured (SI units)."""

    collisions: int = 0
    """Ground-truth collision episodes (a pair of arms starting to touch)."""
    collision_steps: int = 0
    """Sampling instants at which some pair of arms touched."""
    max_penetration_m: float = 0.0
    min_clearance_m: float = math.inf
    """Smallest signed distance (m) between any two arms so far; negative = penetration;
    ``inf`` if no two arms came within the scene's ``distmax``."""
    min_clearance_t: float = math.nan
    """When (s) :attr:`min_clearance_m` happened."""
    min_clearance_pair: tuple[str, str] | None = None
    pair_min_clearance_m: dict[tuple[str, str], float] = field(default_factory=dict)
    steps: int = 0
    """Sampling instants simulated."""
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    """Wall-clock time spent in :meth:`LockstepSim.advance`."""
    feedback_sent: int = 0
    feedback_dropped: int = 0

    @property
    def realtime_factor(self) -> float:
        """Simulated time per wall-clock time (``inf`` before any measurable work)."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0.0 else math.inf


class LockstepSim:
    """The cell's controllers, ground truth and feedback link in virtual time.

    ``q_start`` maps arm names to their initial configurations (rad); an arm left out starts
    at its cell ``home_q`` (all zero if none).  ``feedback_delay_s`` overrides
    ``timing.feedback_delay_s``; ``faults`` adds link faults; ``deviations`` makes arms'
    controllers depart from the modelled path
    (:class:`~cospace.sim_backend.controller.PathDeviation`); ``distmax`` (m) is how far clearance
    is measured exactly.
    """

    def __init__(
        self,
        cell: CellConfig,
        q_start: dict[str, FloatArray] | None = None,
        *,
        feedback_delay_s: float | None = None,
        faults: FeedbackFaults | None = None,
        distmax: float = DEFAULT_DISTMAX,
        queue_limit: int = MOTION_QUEUE_LIMIT,
        deviations: dict[str, PathDeviation] | None = None,
    ) -> None:
        q_start = dict(q_start or {})
        deviations = dict(deviations or {})
        unknown = (set(q_start) | set(deviations)) - {a.name for a in cell.arms}
        if unknown:
            names = ", ".join(sorted(unknown))
            raise ValueError(f"q_start or deviations names unknown arms: {names}")
        self.deviations = deviations
        self.cell = cell
        timing = cell.timing
        self.dt = timing.sampling_period_s
        ratio = timing.feedback_period_s / self.dt
        self._fb_every = round(ratio)
        if self._fb_every < 1 or abs(ratio - self._fb_every) > 1e-6:
            raise ValueError(
                f"feedback_period_s ({timing.feedback_period_s}) must be a whole multiple of "
                f"sampling_period_s ({self.dt})"
            )
        self.feedback_delay_s = (
            timing.feedback_delay_s if feedback_delay_s is None else feedback_delay_s
        )
        if self.feedback_delay_s < 0.0:
            raise ValueError("feedback_delay_s must be non-negative (s)")
        self.faults = faults or FeedbackFaults()
        self._rng = np.random.default_rng(self.faults.seed)
        self.arms: tuple[str, ...] = tuple(a.name for a in cell.arms)
        self.controllers: dict[str, EmulatedController] = {
            a.name: EmulatedController(
                a,
                timing,
                q_start.get(a.name),
                queue_limit=queue_limit,
                deviation=deviations.get(a.name),
            )
            for a in cell.arms
        }
        self.scene = CellScene(cell, distmax=distmax)
        for name, ctrl in self.controllers.items():
            self.scene.set_q(name, ctrl.q)
        self._scene_q: dict[str, FloatArray] = {n: c.q for n, c in self.controllers.items()}
        self.stats = SimStats()
        self.clearance_now: dict[tuple[str, str], float] = {}
        """Ground-truth clearance (m) of each pair of arms closer than ``distmax``, as of the
        last step any arm moved (for traces)."""
        self._k = -1
        self._seq = 0
        self._in_contact: set[tuple[str, str]] = set()
        self._link: list[tuple[float, int, Feedback]] = []  # heap on (t_delivered, seq)
        self._frozen_q: dict[tuple[str, int], FloatArray] = {}
        self._until = -math.inf

    # --- inputs -----------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Time (s) of the last simulated sampling instant (``-dt`` before the first)."""
        return self._k * self.dt

    def send(self, arm: str, cmd: ControllerCommand, now: float) -> None:
        """Deliver ``cmd`` to ``arm``'s controller at time ``now`` (s).

        ``now`` may lie ahead (the command waits on the way) but not before the last simulated
        instant, which the controller has already run.
        """
        if arm not in self.controllers:
            raise KeyError(f"unknown arm {arm!r}; arms: {', '.join(self.arms)}")
        if now < max(0.0, self.t) - _EPS:
            raise ValueError(
                f"send at t = {now:.6f} s is before the last simulated instant "
                f"({self.t:.6f} s): advance to the sending time first"
            )
        self.controllers[arm].receive(cmd, now)

    # --- state ------------------------------------------------------------------------------

    def q(self, arm: str) -> FloatArray:
        """``arm``'s joint angles (rad) at the last instant (a copy)."""
        return np.array(self.controllers[arm].q)

    def busy(self, arm: str) -> bool:
        """True while ``arm``'s controller has a command executing, queued or on its way."""
        return self.controllers[arm].busy

    def idle(self) -> bool:
        """True when no controller is busy."""
        return not any(c.busy for c in self.controllers.values())

    def planned_path(self, arm: str) -> FloatArray | None:
        """Joint samples (rad) ``arm``'s controller will report for the command it executes now,
        one per sampling instant (read-only), or None when it is idle."""
        return self.controllers[arm].planned_path

    def tool_pose(self, arm: str) -> FloatArray:
        """``arm``'s tool pose ``X_WT`` (4x4, m, in W) at the last instant."""
        return self.controllers[arm].tool_pose()

    def frozen_report(self, arm: str, t: float) -> FloatArray | None:
        """The q (rad) ``arm``'s reports are frozen at, if a freeze of :class:`FeedbackFaults`
        covering time ``t`` (s) has taken its first measurement; else None (a copy)."""
        for i, (f_arm, t_from, t_to) in enumerate(self.faults.freeze):
            if f_arm == arm and t_from - _EPS <= t <= t_to + _EPS and (arm, i) in self._frozen_q:
                return np.array(self._frozen_q[(arm, i)])
        return None

    # --- the loop ---------------------------------------------------------------------------

    def advance(self, until: float) -> list[SimEvent]:
        """Simulate every sampling instant up to ``until`` (s); the events up to then, by time."""
        wall0 = time.perf_counter()
        out: list[tuple[float, int, SimEvent]] = []
        k_end = math.floor(until / self.dt + _EPS)
        for k in range(self._k + 1, k_end + 1):
            self._tick(k, out)
        while self._link and self._link[0][0] <= until + _EPS:
            t_del, seq, fb = heapq.heappop(self._link)
            out.append((t_del, seq, fb))
        if len(out) > 1:
            out.sort(key=_time_seq)
        self._until = max(self._until, until)
        self.stats.wall_time_s += time.perf_counter() - wall0
        return [e for _, _, e in out]

    def advance_until_idle(self, limit: float, step: float = 1.0) -> list[SimEvent]:
        """Advance in ``step`` s chunks until every controller is idle (then to the next
        feedback delivery time) or ``limit`` (s) is reached; all events, by time."""
        events: list[SimEvent] = []
        t = max(self.t, 0.0)
        while t < limit - _EPS:
            t = min(limit, t + step)
            events.extend(self.advance(t))
            if self.idle():
                break
        return events

    def _push(self, out: list[tuple[float, int, SimEvent]], t: float, event: SimEvent) -> None:
        out.append((t, self._seq, event))
        self._seq += 1

    def _tick(self, k: int, out: list[tuple[float, int, SimEvent]]) -> None:
        t = k * self.dt
        self._k = k
        moved = k == 0
        for name, ctrl in self.controllers.items():
            for ev in ctrl.step(k):
                self._push(out, t, ev)
            if ctrl.q is not self._scene_q[name]:
                self.scene.set_q(name, ctrl.q)
                self._scene_q[name] = ctrl.q
                moved = True
        stats = self.stats
        stats.steps += 1
        stats.sim_time_s = t
        if moved:
            self._ground_truth(t, out)
        elif self._in_contact:
            stats.collision_steps += 1
        if k % self._fb_every == 0:
            for name, ctrl in self.controllers.items():
                self._measure(name, ctrl.q, t)

    def _ground_truth(self, t: float, out: list[tuple[float, int, SimEvent]]) -> None:
        stats = self.stats
        contacts, distances = self.scene.ground_truth()
        if contacts or self._in_contact:
            self._contacts(t, contacts, out)
        self.clearance_now = distances
        for pair, d in distances.items():
            if d < stats.pair_min_clearance_m.get(pair, math.inf):
                stats.pair_min_clearance_m[pair] = d
            if d < stats.min_clearance_m:
                stats.min_clearance_m = d
                stats.min_clearance_t = t
                stats.min_clearance_pair = pair

    def _contacts(
        self, t: float, contacts: list[Contact], out: list[tuple[float, int, SimEvent]]
    ) -> None:
        """Collision episodes: the pairs touching now (``contacts``) against those of the
        previous instant."""
        stats = self.stats
        touching: dict[tuple[str, str], tuple[float, str, str]] = {}
        for c in contacts:
            pair = (c.arm_a, c.arm_b)
            if c.penetration > touching.get(pair, (0.0, "", ""))[0]:
                touching[pair] = (c.penetration, c.geom_a, c.geom_b)
            stats.max_penetration_m = max(stats.max_penetration_m, c.penetration)
        for pair in sorted(touching):
            if pair not in self._in_contact:
                depth, ga, gb = touching[pair]
                stats.collisions += 1
                self._push(out, t, CollisionEvent(t, pair[0], pair[1], depth, ga, gb))
        self._in_contact = set(touching)
        if touching:
            stats.collision_steps += 1

    def _measure(self, arm: str, q: FloatArray, t: float) -> None:
        faults = self.faults
        stats = self.stats
        stats.feedback_sent += 1
        for i, (f_arm, t_from, t_to) in enumerate(faults.freeze):
            if f_arm == arm and t_from - _EPS <= t <= t_to + _EPS:
                q = self._frozen_q.setdefault((arm, i), q)
        if faults.drop_fraction > 0.0 and self._rng.random() < faults.drop_fraction:
            stats.feedback_dropped += 1
            return
        copies = 1
        if faults.duplicate_fraction > 0.0 and self._rng.random() < faults.duplicate_fraction:
            copies = 2
        for _ in range(copies):
            delay = self.feedback_delay_s
            if faults.jitter_s > 0.0:
                delay += float(self._rng.uniform(0.0, faults.jitter_s))
            fb = Feedback(arm, np.array(q), t, t + delay)
            heapq.heappush(self._link, (fb.t_delivered, self._seq, fb))
            self._seq += 1
