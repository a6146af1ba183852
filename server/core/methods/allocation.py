"""Method 2: partitioned workspace allocation (paper §4.2.3, §5).

Every motion reserves all common elements of its sampled sweep before it is released; a
motion whose elements meet another arm's reservation waits.  Before waiting, the arm goes to
its *waiting position* (WP): the sample of the path closest to the target such that the path
from the current position up to it is free (§4.2.3 Step 3) — once per command, as the paper
does; from the WP it waits for the rest.  As the arm moves, the planner frees the elements the
rest of the motion no longer needs (done by :class:`server.core.planner.Planner` from feedback).

Deadlock (§5): (1) arms that WAIT on each other in a cycle of the wait-for graph, or (2) a
WAITing arm blocked by an IDLE arm (no command to run, so it would never free anything).  One
arm steps aside along +-x, +-y or +-z of W, choosing the direction and distance that frees the
needed elements soonest (shortest expected motion time), whose own path is free and stays in its
workspace.  It does not go back afterwards: its next motion is re-planned from where it stands.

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

from protocol.commands import PtpMove
from server.core import intsets
from server.core.events import Action, Notify, Waiting
from server.core.methods.base import Decision, Method
from server.core.paths import PathError, PathSweep
from server.core.trapezoid import move_duration

if TYPE_CHECKING:
    from server.core.planner import ArmRecord

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

STEP_DIRECTIONS: tuple[tuple[float, float, float], ...] = (
    (1.0, 0.0, 0.0),
    (-1.0, 0.0, 0.0),
    (0.0, 1.0, 0.0),
    (0.0, -1.0, 0.0),
    (0.0, 0.0, 1.0),
    (0.0, 0.0, -1.0),
)
"""Step-aside directions: the six axis directions of W (paper §5, Fig. 13)."""
STEP_DISTANCES = tuple(0.025 * k for k in range(1, 17))
"""Candidate step-aside distances (m): 25 mm to 400 mm in element-sized steps."""
MIN_WP_TRAVEL = 0.01
"""A waiting position closer than this (m, largest link-sphere travel) is not worth a move."""
SAMPLED_POSES = 256
"""Joint-space samples the last-resort step-aside search tries (half near the arm's pose)."""
SAMPLED_SWEEPS = 8
"""Joint lines swept at most for the sampled poses that free everything, nearest first."""
SAMPLE_SEED = 20_130_601
"""Seed of the sampled step-aside search (deterministic: same cell state, same plan)."""
PLAN_CACHE = 64
"""Step-aside plans remembered (per unchanged cell state; see ``plan_step_aside``)."""
MAX_STEP_ASIDES = 6
"""Step-asides made for the same waiting commands before the deadlock is reported as
unresolved (the waiting arms say so) instead of moving the other arm again and again."""


def prefix_sweep(sweep: PathSweep, w: int) -> PathSweep:
    """The part of ``sweep`` from its start to sample ``w`` (segments 0 .. w-1)."""
    keep = sweep.first_segment <= w - 1
    return PathSweep(
        sweep.model,
        sweep.q[: w + 1],
        sweep.s[: w + 1] / max(float(sweep.s[w]), 1e-12),
        sweep.tool_xyz[: w + 1],
        sweep.elements[keep],
        sweep.first_segment[keep],
        np.minimum(sweep.last_segment[keep], w - 1),
        float(np.linalg.norm(sweep.tool_xyz[w] - sweep.tool_xyz[0])),
        sweep.segment_chord[:w],
    )


@dataclass(frozen=True)
class StepAside:
    """A chosen step-aside: the arm, the move, its sweep and expected duration (s)."""

    arm: int
    move: PtpMove
    sweep: PathSweep
    duration: float
    frees_all: bool
    left: int = 0
    """Elements the waiters need that the arm still occupies where the step-aside ends."""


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
        self._unresolved: dict[tuple[str, ...], float] = {}
        """Deadlocks (by their waiting heads) no step-aside resolves, with the time (s) since."""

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
            w = self.waiting_position(sweep, blocked)
            if w >= 1 and float(np.sum(sweep.segment_chord[:w])) >= MIN_WP_TRAVEL:
                part = prefix_sweep(sweep, w)
                move = self.planner.planned_move(rec, part.q[-1], "wp", "W")
                return Decision(go=(move, part))
        names = ", ".join(self.planner.arms[b].name for b in blockers)
        return Decision(reason=f"common elements held by {names}", blocked_by=blockers)

    @staticmethod
    def waiting_position(sweep: PathSweep, blocked: npt.NDArray[np.bool_]) -> int:
        """Index of the WP sample: the last one reachable through free elements only (0: none).

        The first segment meeting a blocked element is ``b``; samples 0 .. b are reachable
        with segments 0 .. b-1, all free, so the WP is sample ``b``.
        """
        return int(np.min(sweep.first_segment[blocked]))

    # ----------------------------------------------------------------- deadlock
    def wait_for_graph(self, now: float) -> dict[int, tuple[int, ...]]:
        """Edges arm -> arms holding what its waiting head motion needs (WAIT arms only)."""
        p = self.planner
        graph: dict[int, tuple[int, ...]] = {}
        for rec in p.arms:
            if rec.state != "WAIT" or rec.head_sweep is None:
                continue
            graph[rec.index] = p.table.blockers(rec.index, rec.head_sweep.elements)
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
        need = [p.arms[w].head_sweep for w in waiters]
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
            plan = self._plan_retreat(arm, waiters)
        else:
            plan = self._plan_step_aside(arm, self.waiters_need(waiters))
        self._plans[key] = plan
        return plan

    def _plan_retreat(self, blocker: int, waiters: list[int]) -> StepAside | None:
        """A waiter's step-aside that clears one of the blocker's ways out (the blocker steps
        aside next): the quickest that leaves none of the way's elements occupied."""
        best: StepAside | None = None
        for way in self._blocked_ways(blocker, self.waiters_need(waiters)):
            for w in waiters:
                plan = self._plan_step_aside(w, way)
                if plan is None or not plan.frees_all:
                    continue
                if best is None or plan.duration < best.duration:
                    best = plan
        return best

    def _axis_candidates(self, arm: int, need_all: IntArray) -> list[tuple[int, float, FloatArray]]:
        """Axis steps of ``arm``'s tool: ``(needed elements left, duration s, q)``, best first.

        Ranked by rest occupancy (cheap: IK + occupancy); the caller sweeps the best ones.
        """
        p = self.planner
        rec = p.arms[arm]
        assert rec.q is not None
        cell = p.cell
        kin = cell.arms[arm].kin
        X0 = kin.fk(rec.q)
        timing = p.timing
        candidates: list[tuple[int, float, float, FloatArray]] = []
        for di, d in enumerate(STEP_DIRECTIONS):
            seed = rec.q
            for dist in STEP_DISTANCES:
                X = X0.copy()
                X[:3, 3] = X0[:3, 3] + dist * np.asarray(d)
                res = kin.ik(X, seed)
                if res.q is None:
                    break
                seed = res.q
                if cell.ews_violation(arm, kin.sphere_centres(res.q)) is not None:
                    break
                rest = cell.occupancy(arm, res.q)
                # judged against everything the waiters need, not only what the arm holds
                # now: a place back on their way must not count as freeing it
                left = int(intsets.intersect(rest, need_all).size)
                dur = move_duration(dist, timing.max_speed_mm_s * 1e-3, timing.accel_time_s)
                candidates.append((left, dur, float(di), res.q))
                if left == 0:
                    break
        candidates.sort(key=lambda c: (c[0], c[1], c[2]))
        return [(left, dur, q) for left, dur, _kind, q in candidates]

    def _plan_step_aside(self, arm: int, need_all: IntArray) -> StepAside | None:
        """The step-aside of ``arm`` that frees the most of what it holds of ``need_all``:
        an axis step of the tool (paper §5) or, when none frees everything, a step back along
        a joint line toward home or to a sampled pose that frees everything; else the best
        partial axis step."""
        p = self.planner
        rec = p.arms[arm]
        if rec.q is None:
            return None
        cell = p.cell
        now_left = int(intsets.intersect(p.table.of(arm), need_all).size)
        if now_left == 0:
            return None
        best: StepAside | None = None
        for left, dur, q_t in self._axis_candidates(arm, need_all):
            if left >= now_left:
                break  # frees nothing: pointless
            try:
                sw = cell.sweep(arm, rec.q, q_target=q_t, refine_ends=True)
            except PathError:
                continue
            if not p.table.is_free_for(arm, sw.elements):
                continue
            move = p.planned_move(rec, q_t, "step_aside", "D")
            best = StepAside(arm, move, sw, dur, left == 0, left)
            break
        if best is not None and best.frees_all:
            return best
        home = self._toward_home(arm, need_all)
        if home is not None and home.frees_all:
            return home  # partial steps along a joint line only crawl: taken when they free all
        sampled = self._sampled_pose(arm, need_all)
        if sampled is not None:
            return sampled
        return best

    def _sampled_pose(self, arm: int, need_all: IntArray) -> StepAside | None:
        """A pose found by sampling joint space that frees everything, reached on a free
        joint line, or None (the last resort of the step-aside search).

        SAMPLED_POSES configurations (uniform within the joint limits, and near the current
        one), from a fixed seed: the search is deterministic.  A pose is kept only if it stays
        in the arm's workspace, puts no link sphere lower than the arm's lowest sphere now or
        at home (no step-aside dives under the table) and occupies nothing the waiters need;
        the nearest (largest joint step) whose joint line is free wins.
        """
        p = self.planner
        rec = p.arms[arm]
        assert rec.q is not None
        cell = p.cell
        kin = cell.arms[arm].kin
        rng = np.random.default_rng(SAMPLE_SEED + arm)
        lo = np.maximum(kin.q_lower, -np.pi)
        hi = np.minimum(kin.q_upper, np.pi)
        n = SAMPLED_POSES // 2
        wide = rng.uniform(lo, hi, size=(n, kin.nq))
        near = np.clip(rec.q + rng.normal(0.0, 0.6, size=(n, kin.nq)), lo, hi)
        qs = np.concatenate([near, wide])
        centres, _tool, _det = kin.path_geometry(qs)
        now_c, _t, _d = kin.path_geometry(np.stack([rec.q, cell.arms[arm].home_q]))
        z_min = float(now_c[:, :, 2].min()) - 1e-6
        ok = centres[:, :, 2].min(axis=1) >= z_min
        step = np.abs(qs - rec.q).max(axis=1)
        found: list[tuple[float, int]] = []
        r = kin.lms.radius
        for i in np.flatnonzero(ok)[np.argsort(step[ok], kind="stable")].tolist():
            if cell.ews_violation(arm, centres[i]) is not None:
                continue
            occ = cell.common_only(cell.grid.occupied(centres[i], r))
            if intsets.intersect(occ, need_all).size:
                continue
            found.append((float(step[i]), i))
            if len(found) >= SAMPLED_SWEEPS:
                break
        timing = p.timing
        for _step, i in found:
            try:
                sw = cell.sweep(arm, rec.q, q_target=qs[i], joint_line=True, refine_ends=True)
            except PathError:
                continue
            if not p.table.is_free_for(arm, sw.elements):
                continue
            dur = move_duration(sw.length, timing.max_speed_mm_s * 1e-3, timing.accel_time_s)
            move = p.planned_move(rec, sw.q[-1], "step_aside", "D")
            return StepAside(arm, move, sw, dur, True, 0)
        return None

    def _blocked_ways(self, arm: int, need_all: IntArray) -> list[IntArray]:
        """Elements of ``arm``'s ways out that would free ``need_all`` but are held by others:
        its joint lines home and its (at most three) best axis steps that free everything."""
        p = self.planner
        rec = p.arms[arm]
        if rec.q is None:
            return []
        ways = [sw.elements for sw in self._home_lines(arm)]
        for left, _dur, q_t in self._axis_candidates(arm, need_all)[:3]:
            if left > 0:
                break
            try:
                ways.append(p.cell.sweep(arm, rec.q, q_target=q_t, refine_ends=True).elements)
            except PathError:
                continue
        return ways

    def _home_lines(self, arm: int) -> list[PathSweep]:
        """Joint-space lines from where ``arm`` stands toward its home pose, valid ones only.

        Three targets: the home pose itself; the arm folded back (every joint but the first at
        its home angle, the base keeps its heading); the base turned home (first joint only).
        A line that leaves the arm's workspace is left out; folding first often keeps an arm
        reaching across the cell clear of the other arm's own workspace.
        """
        p = self.planner
        rec = p.arms[arm]
        assert rec.q is not None
        cell = p.cell
        home_q = cell.arms[arm].home_q
        fold = rec.q.copy()
        fold[1:] = home_q[1:]
        turn = rec.q.copy()
        turn[0] = home_q[0]
        lines: list[PathSweep] = []
        for target in (home_q, fold, turn):
            if float(np.max(np.abs(target - rec.q))) < 1e-6:
                continue
            try:
                lines.append(
                    cell.sweep(arm, rec.q, q_target=target, joint_line=True, refine_ends=True)
                )
            except PathError:
                continue
        return lines

    def _toward_home(self, arm: int, need_all: IntArray) -> StepAside | None:
        """A step back along a joint-space line toward the arm's home pose, or None.

        Axis steps of the tool cannot free a way an arm blocks with its whole body (an arm
        reaching across the cell, a big arm beside a small one); the cell keeps the home pose
        clear, and the joint line to it is what ``goHome`` does.  Of the samples of the lines
        of :meth:`_home_lines` (within their free parts), the one that leaves the fewest
        needed elements, soonest, is chosen.
        """
        p = self.planner
        rec = p.arms[arm]
        assert rec.q is not None
        cell = p.cell
        now_left = int(intsets.intersect(p.table.of(arm), need_all).size)
        timing = p.timing
        best: tuple[int, float, PathSweep, int] | None = None
        for sw in self._home_lines(arm):
            blocked = p.table.blocked_elements(arm, sw.elements)
            w_max = sw.segments if not np.any(blocked) else self.waiting_position(sw, blocked)
            travel = np.concatenate(
                ([0.0], np.cumsum(np.linalg.norm(np.diff(sw.tool_xyz, axis=0), axis=1)))
            )
            for w in range(1, w_max + 1):
                left = int(intsets.intersect(cell.occupancy(arm, sw.q[w]), need_all).size)
                dur = move_duration(
                    float(travel[w]), timing.max_speed_mm_s * 1e-3, timing.accel_time_s
                )
                if best is None or (left, dur) < (best[0], best[1]):
                    best = (left, dur, sw, w)
                if left == 0:
                    break
        if best is None or best[0] >= now_left:
            return None
        left, dur, sw, w = best
        part = sw if w == sw.segments else prefix_sweep(sw, w)
        move = p.planned_move(rec, part.q[-1], "step_aside", "D")
        return StepAside(arm, move, part, dur, left == 0, left)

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
        mover = p.arms[plan.arm]
        for_cmd = mover.head.id if mover.head is not None else plan.move.id
        p.stats.step_asides += 1
        if mover.state == "WAIT":
            mover.head_wp_used = True  # from the new place it goes straight to its target
        p._release(mover, plan.move, for_cmd, plan.sweep, out, now)
        return True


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
