"""Method 2: partitioned workspace allocation (paper §4.2.3, §5).

Every motion reserves all common elements of its sampled sweep before it is released; a
motion whose elements meet another arm's reservation waits.  Before waiting, the arm goes to
its *waiting position* (WP): the sample of the path closest to the target such that the path
from the current position up to it is free (§4.2.3 Step 3) — once per command, as the paper
does; from the WP it waits for the rest.  As the arm moves, the planner frees the elements the
rest of the motion no longer needs (done by :class:`cospace.server.core.planner.Planner` from
feedback).

Deadlock (§5): (1) arms that WAIT on each other in a cycle of the wait-for graph, or (2) a
WAITing arm blocked by an IDLE arm (no command to run, so it would never free anything).  One
arm steps aside along +-x, +-y or +-z of W, choosing the direction and distance that frees the
needed elements soonest (shortest expected motion time), whose own path is free and stays in its
workspace.  Once the way is free it goes back to its last commanded pose, unless its next
motion is queued first, which is then planned from where it stands
(:mod:`cospace.server.core.put_back`).

Which arm steps aside:
- case (2): the IDLE arm (the paper: the waiting arm has not completed its motion, so it has
  priority);
- case (1): of the arms in the cycle, the one whose step-aside frees what the next arm in the
  cycle needs soonest; ties go to the arm whose waiting command arrived later (the earlier one
  keeps its turn), then to the higher arm index.  Choosing by the step-aside's own cost keeps
  the lost time smallest; the arrival tie-break keeps first-come-first-served fairness.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import PtpMove
from cospace.protocol.planner_events import Waiting
from cospace.server.core import intsets
from cospace.server.core.actions import Action, Notify
from cospace.server.core.methods.base import Decision, Method
from cospace.server.core.methods.step_aside import (
    StepAside,
    StepAsideSearch,
    free_prefix,
    prefix_sweep,
)
from cospace.server.core.paths import PathSweep

if TYPE_CHECKING:
    from cospace.server.core.planner import ArmRecord

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

MIN_WP_TRAVEL = 0.01
"""A waiting position closer than this along the path (m, summed largest link-sphere travel per
segment) is not worth a move of its own (it costs the command overhead): every method that uses
WPs keeps this rule (:meth:`Allocation.choose_waiting_position`)."""
PLAN_CACHE = 64
"""Step-aside plans remembered (per unchanged cell state; see ``plan_step_aside``)."""
DEADLOCK_LOG = 32
"""Unresolved deadlocks remembered for explanation (:attr:`Allocation.deadlock_log`)."""
MAX_STEP_ASIDES = 6
"""Step-asides made for the same waiting commands before the deadlock is reported as
unresolved (the waiting arms say so) instead of moving the other arm again and again."""


@dataclass(frozen=True)
class DeadlockFailure:
    """The cell when waiting commands failed for a deadlock no step-aside resolved (read by
    ``cospace verify random --explain``; plain data, copies)."""

    t: float
    """Planner time (s)."""
    blocker: int
    """The arm that keeps the space (its index)."""
    waiters: tuple[int, ...]
    q: tuple[FloatArray | None, ...]
    """Every arm's believed configuration (rad), by index."""
    need: IntArray
    """Every element the waiters' motions needed."""
    owner: IntArray
    """The reservation table's owner per element (-1 free)."""
    why: str


class Allocation(Method):
    """Partitioned workspace allocation (faithful method 2).

    Args:
        use_waiting_positions: go to a WP before waiting (paper: yes).
        idle_grace_s: an IDLE arm counts as a deadlock party only after being idle this long
            (s), so an application that sends its next command right after ``done`` is not
            pushed aside in between.
    """

    name = "allocation"
    reserves = True
    needs_sweep = True

    def __init__(self, use_waiting_positions: bool = True, idle_grace_s: float = 0.1) -> None:
        self.use_waiting_positions = use_waiting_positions
        self.idle_grace_s = idle_grace_s
        self._step_count: dict[tuple[str, ...], int] = {}
        self._plans: dict[tuple[object, ...], StepAside | None] = {}
        self._search: StepAsideSearch | None = None
        self._unresolved: dict[tuple[str, ...], float] = {}
        """Deadlocks (by their waiting heads) no step-aside resolves, with the time (s) since."""
        self.deadlock_log: list[DeadlockFailure] = []
        """The last DEADLOCK_LOG unresolved deadlocks that failed commands (for explanation)."""

    @property
    def search(self) -> StepAsideSearch:
        """The step-aside search over this method's planner (made on first use)."""
        if self._search is None or self._search.planner is not self.planner:
            self._search = StepAsideSearch(self.planner)
        return self._search

    # ------------------------------------------------------------------ release
    def decide(
        self, rec: ArmRecord, head: PtpMove, sweep: PathSweep | None, now: float
    ) -> Decision:
        """Go if the whole sweep is free; else to the WP (once per command); else wait."""
        assert sweep is not None
        table = self.planner.table
        blocked = table.blocked_elements(rec.index, sweep.elements)
        if not np.any(blocked):
            return Decision(go=(head, sweep))
        blockers = table.blockers(rec.index, sweep.elements)
        if self.use_waiting_positions and not rec.head_wp_used:
            w = self.choose_waiting_position(rec, sweep, blocked, now)
            if w is not None:
                part = prefix_sweep(sweep, w)
                move = self.planner.planned_move(rec, part.q[-1], "wp", "W")
                return Decision(go=(move, part))
        names = ", ".join(self.planner.arms[b].name for b in blockers)
        return Decision(reason=f"common elements held by {names}", blocked_by=blockers)

    def choose_waiting_position(
        self, rec: ArmRecord, sweep: PathSweep, blocked: npt.NDArray[np.bool_], now: float
    ) -> int | None:
        """The sample of ``sweep`` to wait at, or None to wait where the arm stands.

        The candidates are the samples reachable through free elements only
        (:meth:`waiting_position`) at least :data:`MIN_WP_TRAVEL` along the path, farthest
        first; :meth:`pick_waiting_position` chooses among them (every method that uses WPs
        shares this rule and overrides only the pick).
        """
        w_max = self.waiting_position(sweep, blocked)
        if w_max < 1:
            return None
        travel = np.cumsum(sweep.segment_chord[:w_max])
        w_min = int(np.searchsorted(travel, MIN_WP_TRAVEL)) + 1
        candidates = range(w_max, w_min - 1, -1)
        return self.pick_waiting_position(rec, sweep, blocked, candidates, now)

    def pick_waiting_position(
        self,
        rec: ArmRecord,
        sweep: PathSweep,
        blocked: npt.NDArray[np.bool_],
        candidates: range,
        now: float,
    ) -> int | None:
        """Method 2's pick (paper §4.2.3): the farthest candidate (None when there is none)."""
        return candidates[0] if len(candidates) else None

    @staticmethod
    def waiting_position(sweep: PathSweep, blocked: npt.NDArray[np.bool_]) -> int:
        """Index of the WP sample: the last one reachable through free elements only (0: none)."""
        return free_prefix(sweep, blocked)

    # ----------------------------------------------------------------- deadlock
    def wait_for_graph(self, now: float) -> dict[int, tuple[int, ...]]:
        """Edges arm -> arms holding what its waiting head motion needs (WAIT arms only; a
        waiting marker or dwell needs its arm's return, :meth:`Planner.needed_sweep`)."""
        p = self.planner
        graph: dict[int, tuple[int, ...]] = {}
        for rec in p.arms:
            need = p.needed_sweep(rec)
            if rec.state != "WAIT" or need is None:
                continue
            graph[rec.index] = p.table.blockers(rec.index, need.elements)
        return graph

    def find_deadlock(self, now: float) -> tuple[int, list[int]] | None:
        """``(arm to step aside, arms it blocks)`` if the wait-for graph is deadlocked."""
        p = self.planner
        graph = self.wait_for_graph(now)
        # case (2): a waiting arm blocked by an idle arm
        for waiter in sorted(graph):
            for b in graph[waiter]:
                rb = p.arms[b]
                if rb.state == "IDLE" and not rb.queue and now - rb.idle_since >= self.idle_grace_s:
                    return b, [w for w in graph if b in graph[w]]
        # case (1): a cycle of waiting arms
        cycle = _find_cycle(graph)
        if cycle is None:
            return None
        best: tuple[float, float, int, int] | None = None
        for i, a in enumerate(cycle):
            victim_of = cycle[i - 1]  # cycle[i-1] waits on a
            plan = self.plan_step_aside(a, [victim_of])
            arrival = p.arms[a].queue[0][1] if p.arms[a].queue else 0.0
            cost = plan.duration if plan is not None else float("inf")
            key = (cost, -arrival, -a, a)
            if best is None or key < best:
                best = key
        assert best is not None
        a = best[3]
        return a, [w for w in graph if a in graph[w]]

    def waiters_need(self, waiters: list[int]) -> IntArray:
        """Every element the ``waiters``' head motions need (their whole sweeps)."""
        p = self.planner
        need = [p.needed_sweep(p.arms[w]) for w in waiters]
        sets = [sw.elements for sw in need if sw is not None]
        return intsets.unique(np.concatenate(sets)) if sets else np.empty(0, dtype=np.int64)

    def _snapshot(self) -> tuple[object, ...]:
        """What a step-aside plan depends on: every arm's position, motion, head and holdings."""
        p = self.planner
        return tuple(
            (
                None if r.q is None else r.q.tobytes(),
                r.state,
                None if r.inflight is None else r.inflight.id,
                r.progress,
                None if r.head is None else r.head.id,
                p.table.count_of(r.index),
            )
            for r in p.arms
        )

    def plan_step_aside(
        self, arm: int, waiters: list[int], *, retreat: bool = False
    ) -> StepAside | None:
        """The step-aside of ``arm`` that frees what ``waiters`` need soonest, or None.

        ``retreat``: ``arm`` cannot step aside (its ways out are held by the waiters): plan
        instead a waiter's step back toward its home that clears one of ``arm``'s ways home
        (the returned plan's ``arm`` is then that waiter).
        Plans are remembered for an unchanged cell (same positions, motions, heads and
        holdings), so a deadlock that nothing can resolve costs one search, not one per tick.
        """
        key = (arm, tuple(waiters), retreat, self._snapshot())
        if key in self._plans:
            return self._plans[key]
        if len(self._plans) >= PLAN_CACHE:
            self._plans.clear()
        if retreat:
            plan = self.search.retreat(arm, waiters, self.waiters_need(waiters))
        else:
            plan = self.search.plan(arm, self.waiters_need(waiters))
        self._plans[key] = plan
        return plan

    def resolve(self, now: float, out: list[Action]) -> bool:
        """Break a deadlock by one step-aside; True if a motion was released."""
        p = self.planner
        if not any(r.state == "WAIT" for r in p.arms):
            return False  # the wait-for graph has WAIT arms only: no deadlock without one
        if any(
            r.state == "BUSY"
            and isinstance(r.inflight, PtpMove)
            and r.inflight.origin == "step_aside"
            for r in p.arms
        ):
            return False
        found = self.find_deadlock(now)
        if found is None:
            return False
        arm, waiters = found
        rec = p.arms[arm]
        heads = [p.arms[w].head for w in waiters]
        key = tuple(sorted(str(h.id) for h in heads if h is not None))
        plan = None
        if self._step_count.get(key, 0) < MAX_STEP_ASIDES:
            retreat = False
            plan = self.plan_step_aside(arm, waiters)
            if plan is None:
                retreat = True
                plan = self.plan_step_aside(arm, waiters, retreat=True)
            if plan is not None and not p.table.is_free_for(plan.arm, plan.sweep.elements):
                self._plans.clear()  # a remembered plan no longer fits: plan afresh
                plan = self.plan_step_aside(arm, waiters, retreat=retreat)
        if plan is None:
            why = (
                "no step-aside found"
                if self._step_count.get(key, 0) < MAX_STEP_ASIDES
                else f"still blocked after {MAX_STEP_ASIDES} step-asides"
            )
            since = self._unresolved.get(key)
            if since is None:
                self._unresolved[key] = now
                for w in waiters:
                    wr = p.arms[w]
                    if wr.head is not None:
                        reason = f"deadlock with {rec.name} unresolved: {why}"
                        out.append(Notify(wr.name, Waiting(wr.head.id, reason, (rec.name,))))
                return False
            limit = p.timing.deadlock_fail_s
            if now - since < limit:
                return False
            # bounded waiting: every accepted command ends, done or failed with a reason
            del self._unresolved[key]
            self.deadlock_log.append(
                DeadlockFailure(
                    now,
                    arm,
                    tuple(waiters),
                    tuple(None if r.q is None else r.q.copy() for r in p.arms),
                    self.waiters_need(waiters).copy(),
                    p.table.owner.astype(np.int64),
                    why,
                )
            )
            del self.deadlock_log[:-DEADLOCK_LOG]
            for w in waiters:
                reason = (
                    f"deadlock with {rec.name} unresolved for {limit:g} s ({why}): the path "
                    f"needs space {rec.name} keeps occupying; move {rec.name} or choose "
                    "another target"
                )
                p.fail_head(p.arms[w], "deadlock", reason, out, now)
            return True
        self._unresolved.pop(key, None)
        self._step_count[key] = self._step_count.get(key, 0) + 1
        if len(self._step_count) > 1024:
            self._step_count.clear()
            self._unresolved.clear()
        if plan.then is not None:
            self.search.next_move[plan.arm] = plan.then
        else:
            self.search.next_move.pop(plan.arm, None)
        p.release_step_aside(p.arms[plan.arm], plan.move, plan.sweep, out, now)
        return True

    def keeps_aside(self, arm: int) -> bool:
        """True while ``arm`` has made the first move of a two-move step-aside, has nothing
        queued and another arm still waits: the second move comes at the next step-aside (the
        deadlock check sees the arm idle), not the return first
        (paper seed 1040 made the same first move six times, returning between, and failed)."""
        if self._search is None or arm not in self._search.next_move:
            return False
        if self.planner.arms[arm].queue:
            # its application's next command is served by the return (a marker, a dwell): it
            # waits in WAIT, where the deadlock check would not see it idle and the second move
            # would never come
            return False
        return any(r.state == "WAIT" and r.index != arm for r in self.planner.arms)


def _find_cycle(graph: dict[int, tuple[int, ...]]) -> list[int] | None:
    """A cycle of the wait-for graph as a list of arms (each waits on the next), or None."""
    color: dict[int, int] = {}
    stack: list[int] = []

    def visit(u: int) -> list[int] | None:
        color[u] = 1
        stack.append(u)
        for v in graph.get(u, ()):
            if v not in graph:
                continue
            if color.get(v, 0) == 1:
                return stack[stack.index(v) :]
            if color.get(v, 0) == 0:
                found = visit(v)
                if found is not None:
                    return found
        stack.pop()
        color[u] = 2
        return None

    for u in sorted(graph):
        if color.get(u, 0) == 0:
            c = visit(u)
            if c is not None:
                return c
    return None
