"""Putting a displaced arm back: where the application last put it, and via points.

An arm is *displaced* when the planner has moved it (a step-aside, a retreat, a waiting position
whose command then failed) away from the pose its application last put it at: the end of its
last completed application motion, or where it was first seen (:attr:`ArmRecord.put_q
<cospace.server.core.planner.ArmRecord.put_q>`).  Rules (kept by
:class:`cospace.server.core.planner.Planner` for every method that reserves elements):

- *Return*: a displaced arm with no application motion queued goes back to its put pose on the
  joint-space line to it, as soon as that whole line is free for it (reserved first, as every
  motion) and its end does not stand on what a waiting arm's next motion needs that the arm
  does not block already (a return never re-creates the deadlock its step-aside broke), and
  not while the arm stands between the two moves of a two-move step-aside with nothing queued
  and another arm still waiting (the second move comes first).  An
  application motion queued before the return is released is planned from the displaced pose
  instead (no return first).
- *No marker or dwell at a displaced pose*: a gripper command, a dwell or a task marker at the
  head of a displaced arm's queue waits for the return (it serves that command).
- *Around a standing arm*: when the line back is held by an arm that stands (it is not moving,
  so waiting would not free it), the return takes the first way, in this order, whose legs are
  all free now: the way it came (the planner's moves since its put pose retraced, each on its
  own path model: :func:`retrace_way`), poses toward the arm's home (the cell keeps home clear;
  :func:`home_ways`), then joint poses sampled from a fixed seed, one or two between it and
  its put pose (:func:`sampled_way`).  Each leg is reserved whole at its own release; the way
  taken is remembered and followed on while it stays free.
- *Via points*: an application motion whose modelled path from the displaced pose does not
  exist (unreachable on a straight tool line, a branch flip, out of the workspace) is reached
  through the pose the arm was displaced from, or else through its put pose: a joint-line move
  there first, then the motion from there.

Units: rad (configurations), s (planner time).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import PtpMove
from cospace.server.core import intsets
from cospace.server.core.methods.step_aside import StepAsideSearch
from cospace.server.core.paths import PathError, PathSweep

if TYPE_CHECKING:
    from cospace.server.core.planner import ArmRecord, Planner

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

RETURN_TOLERANCE = 1e-3
"""Joint distance (rad, max-norm) within which an arm counts as standing at its put pose
(feedback read back after a lost link differs from the modelled pose by encoder noise)."""
WAY_SAMPLES = 128
"""Joint poses sampled for ways back around a standing arm: half near the put pose, half
across the joint limits (:func:`sampled_way`)."""
WAY_SEED = 20_261_226
"""Seed of those samples (deterministic: the same cell state gives the same way back)."""
WAY_SPREAD = 0.6
"""Standard deviation (rad, per joint) of the samples drawn near the put pose."""
WAY_ENDS = 6
"""Sampled poses with a free line into the put pose a sampled way looks for (nearest first)."""
WAY_FIRST = 4
"""Intermediate poses with a free line from where the arm stands a way through two sampled
poses may start with."""
WAY_SWEEPS = 32
"""Legs of sampled ways swept at most per search (an estimate orders them; a sweep decides:
about as many as the step-aside search sweeps at most)."""

MAX_CAME_BY = 8
"""Planner moves of one arm remembered for retracing (:func:`came_by`)."""

Via = tuple[FloatArray, bool]
"""A pose on a way back (rad) and whether the leg to it is the tool line (the arm's path model,
as a ``linear`` arm's step-aside went) rather than the joint line."""


def _near(a: FloatArray, b: FloatArray) -> bool:
    """True when configurations ``a`` and ``b`` (rad) are within RETURN_TOLERANCE (max-norm)."""
    return float(np.max(np.abs(a - b))) <= RETURN_TOLERANCE


def displaced(rec: ArmRecord) -> bool:
    """True when ``rec``'s believed pose is not the pose its application last put it at."""
    if rec.q is None or rec.put_q is None:
        return False
    return float(np.max(np.abs(rec.q - rec.put_q))) > RETURN_TOLERANCE


def line_to(planner: Planner, rec: ArmRecord, target: FloatArray) -> PathSweep | None:
    """The joint-space line of ``rec`` from where it stands to ``target`` (refined at both
    ends, as step-asides are), or None when it leaves the arm's workspace."""
    assert rec.q is not None
    try:
        return planner.cell.sweep(
            rec.index, rec.q, q_target=target, joint_line=True, refine_ends=True
        )
    except PathError:
        return None


def forget_way(rec: ArmRecord) -> None:
    """``rec`` is at its put pose, was given a new one, or stands where it is not known: the
    way it came and the way back it followed no longer apply."""
    rec.came_by.clear()
    rec.return_way = None


def retraced(rec: ArmRecord) -> None:
    """``rec`` ended a leg of its return short of its put pose: if that leg retraced the latest
    planner move of :attr:`ArmRecord.came_by <cospace.server.core.planner.ArmRecord.came_by>`
    (it now stands where that move started), the move is undone; else it went another way and
    the way it came no longer leads back from here."""
    q = rec.q
    if q is not None and rec.came_by and _near(rec.came_by[-1][0], q):
        rec.came_by.pop()
    else:
        rec.came_by.clear()


def came_by(rec: ArmRecord, sweep: PathSweep) -> None:
    """The planner releases a move of ``rec`` along ``sweep`` that takes it away from where its
    application put it (a step-aside, a retreat, a waiting position): noted for
    :func:`retrace_way` (the latest MAX_CAME_BY only; a way back from the oldest kept then
    ends on the joint line to the put pose)."""
    rec.came_by.append((sweep.q[0].copy(), sweep.q[-1].copy(), sweep.model == "linear"))
    del rec.came_by[:-MAX_CAME_BY]


def return_sweep(planner: Planner, rec: ArmRecord) -> PathSweep | None:
    """The sweep of ``rec``'s return to its put pose (cached on the record until it moves)."""
    assert rec.put_q is not None
    if rec.return_sweep is None:
        rec.return_sweep = line_to(planner, rec, rec.put_q)
    return rec.return_sweep


def home_ways(planner: Planner, rec: ArmRecord) -> list[list[FloatArray]]:
    """Ways back for ``rec`` around a standing arm, as the poses passed through before its put
    pose: folded back (every joint but the first at its home angle), home itself, the base
    turned home (first joint only), folded then turned to the put pose's heading still
    folded, and the put pose's folded form alone (retract, turn, reach out)."""
    assert rec.q is not None and rec.put_q is not None
    home = planner.cell.arms[rec.index].home_q
    fold = rec.q.copy()
    fold[1:] = home[1:]
    turn = rec.q.copy()
    turn[0] = home[0]
    fold_put = rec.put_q.copy()
    fold_put[1:] = home[1:]
    ways = [[fold], [home], [turn], [fold, fold_put], [fold_put]]
    out: list[list[FloatArray]] = []
    seen: set[bytes] = set()
    for way in ways:
        way = [v for v in way if float(np.max(np.abs(v - rec.q))) > RETURN_TOLERANCE]
        key = b"".join(v.tobytes() for v in way)
        if way and key not in seen:
            seen.add(key)
            out.append(way)
    return out


def retrace_way(planner: Planner, rec: ArmRecord) -> list[Via] | None:
    """The way ``rec`` came since its put pose, backwards: the start of each planner move of
    :attr:`ArmRecord.came_by <cospace.server.core.planner.ArmRecord.came_by>` (latest first),
    each reached on the path model its move took (a tool-line step-aside back along its tool
    line), then the put pose on the joint line if the first move did not start there.  None
    when the arm does not stand where the latest of those moves ended (it went elsewhere)."""
    assert rec.q is not None and rec.put_q is not None
    if not rec.came_by:
        return None
    if not _near(rec.came_by[-1][1], rec.q):
        return None
    way: list[Via] = [(start, tool) for start, _end, tool in reversed(rec.came_by)]
    if not _near(way[-1][0], rec.put_q):
        way.append((rec.put_q, False))
    return way


def _sweep_leg(planner: Planner, rec: ArmRecord, q: FloatArray, via: Via) -> PathSweep | None:
    """The leg of ``rec`` from ``q`` to ``via`` (refined at both ends), or None if it leaves
    the arm's workspace or has no modelled path."""
    target, tool = via
    try:
        return planner.cell.sweep(
            rec.index, q, q_target=target, joint_line=not tool, refine_ends=True
        )
    except PathError:
        return None


def _legs(planner: Planner, rec: ArmRecord, way: list[FloatArray]) -> list[PathSweep] | None:
    """The joint lines of ``rec`` through ``way`` to its put pose, or None if one leaves its
    workspace."""
    assert rec.put_q is not None
    return _way_legs(planner, rec, [(v, False) for v in [*way, rec.put_q]])


def _way_legs(planner: Planner, rec: ArmRecord, way: list[Via]) -> list[PathSweep] | None:
    """The legs of ``rec`` from where it stands through ``way`` (which ends at its put pose),
    or None if one leaves its workspace."""
    assert rec.q is not None
    legs: list[PathSweep] = []
    q = rec.q
    for via in way:
        leg = _sweep_leg(planner, rec, q, via)
        if leg is None:
            return None
        legs.append(leg)
        q = via[0]
    return legs


def _ahead(rec: ArmRecord, way: list[Via]) -> list[Via]:
    """What is left of a remembered ``way`` for ``rec``: the poses after the last one it
    stands at (all of it when it stands at none)."""
    assert rec.q is not None
    for i in range(len(way) - 1, -1, -1):
        if _near(way[i][0], rec.q):
            return way[i + 1 :]
    return way


def way_samples(planner: Planner, rec: ArmRecord) -> FloatArray:
    """WAY_SAMPLES joint poses of ``rec`` from the fixed seed (half near its put pose, so the
    same from every pose on a way back), those that stay in its workspace and put no link
    sphere lower than its lowest where it stands, at home or at its put pose (rad, (m, nq))."""
    assert rec.q is not None and rec.put_q is not None
    arm = planner.cell.arms[rec.index]
    kin = arm.kin
    rng = np.random.default_rng(WAY_SEED + rec.index)
    lo = np.maximum(kin.q_lower, -np.pi)
    hi = np.minimum(kin.q_upper, np.pi)
    n = WAY_SAMPLES // 2
    near = np.clip(rec.put_q + rng.normal(0.0, WAY_SPREAD, size=(n, kin.nq)), lo, hi)
    wide = rng.uniform(lo, hi, size=(n, kin.nq))
    qs = np.concatenate([near, wide])
    centres, _tool, _det = kin.path_geometry(qs)
    ref, _t, _d = kin.path_geometry(np.stack([rec.q, arm.home_q, rec.put_q]))
    ok = centres[:, :, 2].min(axis=1) >= float(ref[:, :, 2].min()) - 1e-6
    for i in np.flatnonzero(ok).tolist():
        if planner.cell.ews_violation(rec.index, centres[i]) is not None:
            ok[i] = False
    return np.asarray(qs[ok], dtype=np.float64)


class _Budget:
    """Legs of sampled ways still to be swept in one search (WAY_SWEEPS at first)."""

    def __init__(self, left: int) -> None:
        self.left = left

    def free_leg(
        self, planner: Planner, rec: ArmRecord, q: FloatArray, target: FloatArray
    ) -> PathSweep | None:
        """The joint line of ``rec`` from ``q`` to ``target`` if it stays in the workspace and
        is free for the arm (one sweep spent), else None (also when none is left)."""
        if self.left <= 0:
            return None
        self.left -= 1
        leg = _sweep_leg(planner, rec, q, (target, False))
        if leg is None or planner.table.blockers(rec.index, leg.elements):
            return None
        return leg


def sampled_way(planner: Planner, rec: ArmRecord) -> tuple[list[Via], PathSweep] | None:
    """A way back for ``rec`` through one or two sampled joint poses (:func:`way_samples`),
    joint lines only, every leg swept and free now: ``(way, its first leg)``, or None.

    An arm standing beside the put pose closes most lines into it, so those are swept first:
    the samples whose line to the put pose looks free (no element another arm holds at the
    poses :meth:`StepAsideSearch.crossing` checks), nearest the put pose first; each found free
    is tried on the line from where the arm stands (swept whatever the estimate says: there
    are few), until WAY_ENDS are found that this line does not reach.  Those are then reached
    through one of WAY_FIRST samples with a free line from here (those that look free first,
    then nearest first), the pairs whose line looks free nearest first.  At most WAY_SWEEPS
    legs are swept in all.
    """
    assert rec.q is not None and rec.put_q is not None
    qs = way_samples(planner, rec)
    if len(qs) == 0:
        return None
    search = StepAsideSearch(planner)
    arm = rec.index
    budget = _Budget(WAY_SWEEPS)
    put: Via = (rec.put_q, False)
    to_put = np.flatnonzero(search.crossing(arm, rec.put_q, qs) == 0)
    to_put = to_put[np.argsort(np.abs(qs[to_put] - rec.put_q).max(axis=1), kind="stable")]
    ends: list[int] = []
    for j in to_put.tolist():
        if len(ends) >= WAY_ENDS or budget.left <= 0:
            break
        if budget.free_leg(planner, rec, qs[j], rec.put_q) is None:
            continue
        first = budget.free_leg(planner, rec, rec.q, qs[j])
        if first is not None:
            return [(qs[j], False), put], first
        ends.append(j)
    if not ends:
        return None
    est = search.crossing(arm, rec.q, qs)
    order = np.lexsort((np.abs(qs - rec.q).max(axis=1), est > 0))
    firsts: list[tuple[int, PathSweep]] = []
    for i in order.tolist():
        if len(firsts) >= WAY_FIRST or budget.left <= 0:
            break
        if i not in ends:
            leg = budget.free_leg(planner, rec, rec.q, qs[i])
            if leg is not None:
                firsts.append((i, leg))
    pairs: list[tuple[float, int, int]] = []
    for n, (i, _leg) in enumerate(firsts):
        on = search.crossing(arm, qs[i], qs[ends]) == 0
        for j, free in zip(ends, on.tolist(), strict=True):
            if free:
                pairs.append((float(np.max(np.abs(qs[j] - qs[i]))), n, j))
    for _d, n, j in sorted(pairs):
        i, first = firsts[n]
        if budget.free_leg(planner, rec, qs[i], qs[j]) is not None:
            return [(qs[i], False), (qs[j], False), put], first
    return None


def return_leg(planner: Planner, rec: ArmRecord) -> tuple[PathSweep | None, tuple[int, ...], bool]:
    """The next leg of ``rec``'s return: ``(sweep, blockers, exists)``.

    The line back if it is free; else, when every arm holding it stands (or there is no line
    back), the first leg of the first way whose legs are all free now, in this order: the way
    remembered from an earlier search, :func:`retrace_way`, the ways of :func:`home_ways`, then
    :func:`sampled_way`; else the line back and the arms holding it.  ``exists`` is False
    when no way back exists at all (no line back, and no way of the first three whose legs
    stay in the workspace even ignoring reservations).
    """
    direct = return_sweep(planner, rec)
    table = planner.table
    blockers = () if direct is None else table.blockers(rec.index, direct.elements)
    if direct is not None and not blockers:
        rec.return_way = None
        return direct, (), True
    if any(planner.arms[b].state == "BUSY" for b in blockers):
        return direct, blockers, True  # it is moving: its space frees as it goes
    if rec.return_way:  # the way taken before, followed on while it stays free
        way = _ahead(rec, rec.return_way)
        legs = _way_legs(planner, rec, way) if way else None
        if legs is not None and not any(table.blockers(rec.index, leg.elements) for leg in legs):
            rec.return_way = way
            return legs[0], (), True
    key = tuple(table.version(a.index) for a in planner.arms)
    if rec.return_via_tried == key:
        return direct, blockers, True
    rec.return_via_tried = key
    exists = direct is not None
    ways: list[list[Via]] = []
    back = retrace_way(planner, rec)
    if back is not None:
        ways.append(back)
    assert rec.put_q is not None
    ways.extend([*[(v, False) for v in way], (rec.put_q, False)] for way in home_ways(planner, rec))
    for way in ways:
        if not way:
            continue
        legs = _way_legs(planner, rec, way)
        if legs is None:
            continue
        exists = True
        held = [table.blockers(rec.index, leg.elements) for leg in legs]
        if not any(held):
            rec.return_way = way
            return legs[0], (), True
        if direct is None and not blockers:
            blockers = next(h for h in held if h)
    found = sampled_way(planner, rec)
    if found is not None:
        rec.return_way, first = found
        return first, (), True
    return direct, blockers, exists


def closed_by(planner: Planner, rec: ArmRecord) -> tuple[int, ...]:
    """The arms that close every way back the planner finds for displaced ``rec``, when each
    of them stands at its own put pose with nothing queued (so nothing will ever free the
    way): the blockers :func:`return_leg` reports for the cell as it is now, having searched
    it.  Empty when ``rec`` is not displaced, moves or has a command queued, when a way is free,
    or when the way is held by an arm that moves, has work or is displaced itself."""
    if not planner.method.reserves or rec.state == "BUSY" or rec.queue or not displaced(rec):
        return ()
    sweep, blockers, _exists = return_leg(planner, rec)
    if sweep is not None and not blockers:
        return ()
    for b in blockers:
        other = planner.arms[b]
        if other.state == "BUSY" or other.queue or displaced(other):
            return ()
    return blockers


def yields_to_waiters(planner: Planner, rec: ArmRecord, sweep: PathSweep) -> tuple[int, ...]:
    """Waiting arms the return along ``sweep`` would newly block where it ends: those whose
    head motion needs an element of ``rec``'s standing shell at the put pose while none of
    what ``rec`` holds now (empty: the return may go)."""
    end = planner.cell.standing_shell(rec.index, sweep.q[-1])
    mine = planner.table.of(rec.index)
    out: list[int] = []
    for other in planner.arms:
        if other.index == rec.index or other.state != "WAIT":
            continue
        need = planner.needed_sweep(other)
        if need is None:
            continue
        if intsets.intersects(end, need.elements) and not intsets.intersects(mine, need.elements):
            out.append(other.index)
    return tuple(out)


def via_point(planner: Planner, rec: ArmRecord, head: PtpMove) -> PathSweep | None:
    """A joint-line move of displaced ``rec`` to a pose from which ``head``'s modelled path
    exists: the pose it was displaced from, else its put pose; None if neither serves."""
    assert rec.q is not None
    seen: list[FloatArray] = []
    for via in (rec.displaced_from, rec.put_q):
        if via is None or float(np.max(np.abs(via - rec.q))) <= RETURN_TOLERANCE:
            continue
        if any(float(np.max(np.abs(via - s))) <= RETURN_TOLERANCE for s in seen):
            continue
        seen.append(via)
        try:
            planner.cell.sweep(rec.index, via, X_target=head.X_WT, q_target=head.q, joint_line=True)
        except PathError:
            continue
        leg = line_to(planner, rec, via)
        if leg is not None:
            return leg
    return None
