"""The fast per-report bookkeeping gives exactly what the straightforward one gives.

A moving arm's every report locates it on its sweep, frees what the rest of the motion no longer
needs (``Planner._progress``, ``ReservationTable.keep_only``) and, under a partial movement
authority, takes over freed elements and projects the report on the path (``Guarded.on_update``,
``Guarded._reached``).  The fast versions keep per-sweep data, a stamp array instead of a sort
and memos of the last configuration and owners seen; here each is compared with a reference
implementation written the plain way (sorting, ``np.isin``, recomputing everything per report):
on random polylines, random reservation operations, random reports along random paths of the
paper cell, and the guarded Table 3 run in lockstep, action by action.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from cospace.protocol.commands import PtpMove
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core import intsets
from cospace.server.core import planner as planner_mod
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import Allocation
from cospace.server.core.methods.guarded import AUTHORITY_TTL_S, Guarded
from cospace.server.core.paths import PathError
from cospace.server.core.planner import DISAGREE_LIMIT, OFF_PATH_TOLERANCE, ArmRecord, Planner
from cospace.server.core.reservations import _STAMP_MAX, FREE, ReservationTable
from tests.server.core.conftest import q_at

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

C11 = (300.0, -250.0, 330.0, 0.0, 0.0, 0.0)
C21 = (300.0, 250.0, 330.0, 0.0, 0.0, 0.0)


# ------------------------------------------------------------------ reference implementations
def reference_keep_only(self: ReservationTable, arm: int, *keep: IntArray) -> int:
    """``keep_only`` by sorting and ``np.isin`` (the implementation before the stamp array)."""
    held = self.of(arm)
    if held.size == 0:
        return 0
    k = np.concatenate([np.asarray(a, dtype=np.int64) for a in keep]) if keep else intsets.EMPTY
    stay = np.isin(held, k)
    freed = held[~stay]
    if freed.size == 0:
        return 0
    self.owner[freed] = FREE
    kept = held[stay]
    kept.setflags(write=False)
    self._held[arm] = kept
    self._version[arm] = self.version(arm) + 1
    self.generation += 1
    return int(freed.size)


def reference_progress(self: Planner, rec: ArmRecord, q: FloatArray) -> list[Any]:
    """``Planner._progress`` recomputing everything from the sweep on every report."""
    out: list[Any] = []
    sweep = rec.inflight_sweep
    assert sweep is not None
    seg, dist = planner_mod._locate(sweep.q, q, rec.progress)
    arm = rec.index
    occ = self.cell.occupancy(arm, q) if self.method.reserves else None
    inside = occ is None or self.table.contains(arm, occ)
    if dist > OFF_PATH_TOLERANCE or not inside:
        rec.disagree += 1
        if not inside or rec.disagree >= DISAGREE_LIMIT:
            out.extend(self._raise_left(rec, dist, inside))
        return out
    rec.disagree = 0
    if seg > rec.progress:
        rec.progress = seg
    if occ is not None:
        self.table.keep_only(arm, np.concatenate((sweep.elements_from(rec.progress), occ)))
    return out


def reference_on_update(self: Guarded, now: float, out: list[Any]) -> None:
    """``Guarded.on_update`` looking at the owners and the limit afresh every time."""
    p = self.planner
    for arm, auth in list(self._auth.items()):
        rec = p.arms[arm]
        if rec.inflight is None or rec.inflight.id != auth.cmd_id:
            self._auth.pop(arm, None)
            continue
        sw = auth.sweep
        if not auth.complete:
            owner = p.table.owner[sw.elements]
            free = sw.elements[owner == FREE]
            if free.size and not p.draining:
                p.table.reserve(arm, free)
            mine = p.table.owner[sw.elements] == arm
            limit = sw.segments if bool(np.all(mine)) else int(sw.first_segment[~mine].min())
            if limit > auth.limit:
                auth.limit = limit
                self.guard_stats.extensions += 1
                self._authorize(rec, auth, now, out)
                continue
        if now >= auth.expires - 0.5 * AUTHORITY_TTL_S:
            self._authorize(rec, auth, now, out)
    self._guard(now, out)


def reference_reached(self: Guarded, rec: ArmRecord, auth: Any, length: float) -> float:
    """``Guarded._reached`` projecting every report afresh (FK per report)."""
    sw = auth.sweep
    seg_end = float(sw.s[min(rec.progress + 1, sw.segments)]) * length
    q = rec.q_report
    if q is None or rec.t_feedback is None:
        return seg_end
    if auth.seen is not None and auth.seen[0] == rec.t_feedback:
        return max(auth.seen[1], float(sw.s[rec.progress]) * length)
    if sw.model == "joint":
        d = sw.q[-1] - sw.q[0]
        x = q - sw.q[0]
    else:
        d = sw.tool_xyz[-1] - sw.tool_xyz[0]
        x = self.planner.cell.arms[rec.index].kin.fk(q)[:3, 3] - sw.tool_xyz[0]
    den = float(np.dot(d, d))
    if den <= 1e-18:
        return seg_end
    u = float(np.dot(x, d)) / den
    auth.seen = (rec.t_feedback, u * length)
    return max(u * length, float(sw.s[rec.progress]) * length)


def use_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    """Put the reference implementations in place of the fast ones."""
    monkeypatch.setattr(ReservationTable, "keep_only", reference_keep_only)
    monkeypatch.setattr(Planner, "_progress", reference_progress)
    monkeypatch.setattr(Guarded, "on_update", reference_on_update)
    monkeypatch.setattr(Guarded, "_reached", reference_reached)


def state(p: Planner) -> tuple[Any, ...]:
    """Everything the bookkeeping decides: every arm's elements, located segment and
    disagreement count, and the guarded method's authorities."""
    arms = tuple((p.table.of(r.index).tolist(), r.progress, r.disagree, r.fault) for r in p.arms)
    auths = getattr(p.method, "_auth", {})
    return arms, sorted((a, v.limit, v.held, v.expires, v.seen) for a, v in auths.items())


# ------------------------------------------------------------------ locating
@pytest.mark.parametrize("seed", range(6))
def test_track_locates_as_the_reference(seed: int) -> None:
    """Same segment and the same distance (bit for bit) from every start, for reports on,
    near and far from random polylines, asked once and again (the memo)."""
    rng = np.random.default_rng(seed)
    for k in (1, 2, 3, 7, 40):
        q = np.cumsum(rng.normal(0.0, 0.05, (k, 6)), axis=0)
        if k > 3:
            q[2] = q[1]  # a zero-length segment
        sw = _Fake(q)
        track = planner_mod._Track(sw)  # type: ignore[arg-type]
        for _ in range(30):
            j = int(rng.integers(0, k))
            x = q[j] + rng.normal(0.0, rng.choice([1e-6, 1e-3, 0.05, 1.0]), 6)
            for start in range(max(1, k - 1)):
                want = planner_mod._locate(q, x, start)
                assert track.locate(x, start) == want
                assert track.locate(x.copy(), start) == want  # from the memo


class _Fake:
    """The part of a sweep locating reads."""

    def __init__(self, q: FloatArray) -> None:
        self.q = q


def test_track_elements_from_as_the_sweep(paper_cell: CellModel) -> None:
    kin = paper_cell.arms[0].kin
    q0 = q_at(paper_cell, "arm1", C11)
    sw = paper_cell.sweep(0, q0, X_target=tool_pose_mm_deg(350.0, 0.0, 200.0, 0.0, 0.0, 0.0))
    assert kin.nq == sw.q.shape[1]
    track = planner_mod._Track(sw)
    for seg in [0, 0, 3, 3, 1, sw.segments - 1, sw.segments, 2]:
        got = track.elements_from(seg)
        assert np.array_equal(got, sw.elements_from(seg))
        assert not got.flags.writeable


# ------------------------------------------------------------------ keep_only
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("wrap", [False, True])
def test_keep_only_frees_what_the_reference_frees(seed: int, wrap: bool) -> None:
    """Random reserves and keeps of three arms (keep arrays with repeats, several at once,
    read-only ones given again: the memo) against a second table running the reference; with
    ``wrap``, the stamp runs over its largest value meanwhile."""
    rng = np.random.default_rng(seed)
    fast, ref = ReservationTable(300), ReservationTable(300)
    if wrap:
        fast._stamp = _STAMP_MAX - 5
    again: list[IntArray] = []
    for _ in range(400):
        arm = int(rng.integers(0, 3))
        if rng.random() < 0.35:
            want = rng.integers(0, 300, int(rng.integers(0, 60)))
            free = np.unique(want[(fast.owner[want] == FREE) | (fast.owner[want] == arm)])
            fast.reserve(arm, free)
            ref.reserve(arm, free)
        else:
            if again and rng.random() < 0.5:
                keep = tuple(again)
            else:
                keep = tuple(
                    rng.integers(0, 300, int(rng.integers(0, 80)))
                    for _ in range(int(rng.integers(0, 3)))
                )
                for a in keep:
                    if rng.random() < 0.7:
                        a.setflags(write=False)
                again = list(keep)
            assert fast.keep_only(arm, *keep) == reference_keep_only(ref, arm, *keep)
        assert np.array_equal(fast.owner, ref.owner)
        for a in range(3):
            assert np.array_equal(fast.of(a), ref.of(a))
            assert fast.version(a) == ref.version(a)
        assert fast.generation == ref.generation
    assert fast.generation > 0


# ------------------------------------------------------------------ a moving arm
def _random_target(rng: np.random.Generator) -> tuple[float, ...]:
    return (
        float(rng.uniform(260.0, 420.0)),
        float(rng.uniform(-260.0, 60.0)),
        float(rng.uniform(180.0, 340.0)),
        float(rng.uniform(-10.0, 10.0)),
        float(rng.uniform(-10.0, 10.0)),
        float(rng.uniform(-30.0, 30.0)),
    )


def _drive(p: Planner, target: tuple[float, ...], rng: np.random.Generator) -> list[Any]:
    """Submit a move of arm1 to ``target`` and feed reports along its sweep: forward, still
    (the same configuration again), back a little, off the path now and then; then its
    ``done``.  Returns every call's actions and the planner's state after it."""
    log: list[Any] = []
    acts = p.submit("arm1", PtpMove("m", X_WT=tool_pose_mm_deg(*target)), 0.0)
    log.append((repr(acts), state(p)))
    sw = p.arm("arm1").inflight_sweep
    if sw is None:
        return log
    t, j, seq = 0.0, 0.0, 0
    q = sw.q[0]
    while j < sw.segments:
        t += 0.01
        seq += 1
        r = rng.random()
        if r < 0.6:
            j = min(j + float(rng.uniform(0.0, 0.8)), float(sw.segments))
        elif r < 0.7:
            j = max(0.0, j - float(rng.uniform(0.0, 1.5)))
        if r < 0.85:  # on the path (or standing where it was)
            i = min(int(j), sw.segments - 1)
            f = j - i
            q = sw.q[i] + f * (sw.q[i + 1] - sw.q[i]) + rng.normal(0.0, 1e-4, sw.q.shape[1])
        elif r < 0.9:
            q = q + rng.normal(0.0, 0.03, sw.q.shape[1])  # off its path
        acts = p.feedback("arm1", q, t, seq=seq)
        log.append((repr(acts), state(p)))
    inflight = p.arm("arm1").inflight
    assert inflight is not None
    acts = p.motion_done("arm1", inflight.id, t + 0.01, seq=seq)
    log.append((repr(acts), state(p)))
    return log


def _run_paths(cell: CellModel, method: Any, seed: int) -> list[Any]:
    rng = np.random.default_rng(seed)
    logs: list[Any] = []
    done = 0
    while done < 3:
        target = _random_target(rng)
        try:
            cell.sweep(0, q_at(cell, "arm1", C11), X_target=tool_pose_mm_deg(*target))
        except (PathError, AssertionError):
            continue
        p = Planner(cell, method())
        p.feedback("arm1", q_at(cell, "arm1", C11), 0.0)
        p.feedback("arm2", q_at(cell, "arm2", C21), 0.0)
        logs.append(_drive(p, target, rng))
        done += 1
    return logs


@pytest.mark.parametrize("seed", range(3))
def test_moving_arm_reservations_as_the_reference(
    paper_cell: CellModel, monkeypatch: pytest.MonkeyPatch, seed: int
) -> None:
    """Random reports along random paths of the paper cell: after every one, the same
    elements held, freed and kept, the same located segment and the same actions."""
    fast = _run_paths(paper_cell, Allocation, seed)
    with monkeypatch.context() as m:
        use_reference(m)
        ref = _run_paths(paper_cell, Allocation, seed)
    assert len(fast) == len(ref) == 3
    for f, r in zip(fast, ref, strict=True):
        assert len(f) == len(r) > 5
        for step, (a, b) in enumerate(zip(f, r, strict=True)):
            assert a == b, f"report {step}"


def test_guarded_table3_decides_as_the_reference(
    paper_cell: CellModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Table 3 twice under ``guarded`` in lockstep (entering space being left, takeovers,
    extensions, holds): every planner call's actions and the bookkeeping after it are those
    of the reference implementations."""
    from cospace.clients.scenarios.table3 import table3_program
    from cospace.server.core.methods import make_method
    from cospace.server.harness.lockstep_run import run_programs
    from cospace.server.harness.scenario_setup import moves, start_configuration

    def run() -> tuple[list[Any], Any]:
        log: list[Any] = []
        originals = {n: getattr(Planner, n) for n in ("feedback", "tick", "motion_done")}

        def logged(name: str) -> Any:
            def call(self: Planner, *args: Any, **kwargs: Any) -> Any:
                out = originals[name](self, *args, **kwargs)
                log.append((name, repr(out), state(self)))
                return out

            return call

        with monkeypatch.context() as m:
            for n in originals:
                m.setattr(Planner, n, logged(n))
            config = paper_cell.config
            arms = [a.name for a in config.arms[:2]]
            programs = {a: moves(a, table3_program(a)) for a in arms}
            q0 = {a: start_configuration(paper_cell, a, table3_program(a)[0][1]) for a in arms}
            method = make_method("guarded")
            result = run_programs(config, paper_cell, method, programs, q0)
        assert isinstance(method, Guarded)
        return log, (round(result.makespan, 3), method.guard_stats)

    fast, fast_end = run()
    with monkeypatch.context() as m:
        use_reference(m)
        ref, ref_end = run()
    assert fast_end == ref_end
    assert fast_end[1].guarded_releases > 0 and fast_end[1].holds > 0
    assert len(fast) == len(ref)
    for step, (a, b) in enumerate(zip(fast, ref, strict=True)):
        assert a == b, f"planner call {step}: {a[0]}"
