"""Displaced arms are put back (``cospace.server.core.put_back``): the return to the last
commanded pose, its events, no marker or dwell at a displaced pose, via points."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from cospace.protocol.commands import Dwell, PtpMove, TaskEnd
from cospace.protocol.planner_events import Displaced, Done, Returned, Started, TaskDone, Waiting
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core.actions import Action, Release
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import Allocation, make_method
from cospace.server.core.paths import PathError, PathSweep
from cospace.server.core.planner import Planner
from cospace.server.core.put_back import displaced
from tests.server.core.conftest import q_at
from tests.server.core.ideal_controller import IdealCell

C11 = (300.0, -250.0, 330.0, 0.0, 0.0, 0.0)
C12 = (350.0, 0.0, 200.0, 0.0, 0.0, 0.0)
C14 = (400.0, -250.0, 330.0, 0.0, 0.0, 0.0)
C21 = (300.0, 250.0, 330.0, 0.0, 0.0, 0.0)
C22 = (350.0, 0.0, 200.0, 0.0, 0.0, 0.0)


def move(cid: str, pose: tuple[float, ...]) -> PtpMove:
    return PtpMove(cid, X_WT=tool_pose_mm_deg(*pose))


def parked(cell: CellModel, method: str = "allocation") -> tuple[Planner, IdealCell]:
    """arm2 parks at C22 with nothing more to do; arm1 is then sent to C12, the same place:
    arm2 must step aside, and cannot come back while arm1 stands there."""
    p = Planner(cell, make_method(method))
    q = {"arm1": q_at(cell, "arm1", C11), "arm2": q_at(cell, "arm2", C21)}
    ic = IdealCell(cell, p, q)
    ic.start()
    ic.submit("arm2", move("b", C22))
    ic.run(t_max=20.0)
    ic.submit("arm1", move("a", C12))
    return p, ic


def on_return_release(ic: IdealCell, p: Planner, seen: Callable[[str, PathSweep], None]) -> None:
    """Call ``seen(arm, sweep)`` for every return the planner releases, as it is released
    (before the ideal controller carries out the actions)."""
    handle = ic._handle

    def check(acts: list[Action]) -> None:
        for a in acts:
            if isinstance(a, Release) and ":return:" in a.command.id:
                sw = p.arm(a.arm).inflight_sweep
                assert sw is not None
                seen(a.arm, sw)
        handle(acts)

    ic._handle = check  # type: ignore[method-assign]


def run_until(ic: IdealCell, done: object, t_max: float) -> None:
    while ic.now < t_max and not done():  # type: ignore[operator]
        ic.step()


def test_a_stepped_aside_idle_arm_returns_once_the_way_is_free(paper_cell) -> None:  # type: ignore[no-untyped-def]
    p, ic = parked(paper_cell)
    put = p.arm("arm2").put_q
    assert put is not None
    run_until(ic, lambda: "a" in ic.completed["arm1"], 60.0)
    assert "a" in ic.completed["arm1"]
    ic.run(t_max=ic.now + 5.0)
    # arm1 stands at C12, where arm2 was put: arm2 stays aside (its return would collide)
    assert displaced(p.arm("arm2"))
    assert not [e for e in ic.notices("arm2") if isinstance(e, Returned)]
    ic.submit("arm1", move("a2", C14))
    ic.run(t_max=ic.now + 60.0)
    ev = ic.notices("arm2")
    aside = [e for e in ev if isinstance(e, Displaced)]
    back = [e for e in ev if isinstance(e, Started) and e.origin == "return"]
    assert len(aside) >= 1 and aside[0].controller_cmd_id.startswith("arm2:step_aside")
    assert len(back) == 1 and back[0].cmd_id == back[0].controller_cmd_id
    assert [e.controller_cmd_id for e in ev if isinstance(e, Returned)] == [back[0].cmd_id]
    assert any(isinstance(e, Done) and e.cmd_id == back[0].cmd_id for e in ev)
    assert float(np.max(np.abs(ic.q["arm2"] - put))) < 1e-6, "back where it was put"
    assert not displaced(p.arm("arm2"))
    assert ic.invariant_failures == []


def test_the_next_command_queued_first_is_planned_from_the_displaced_pose(paper_cell) -> None:  # type: ignore[no-untyped-def]
    p, ic = parked(paper_cell)
    run_until(
        ic,
        lambda: any(
            isinstance(e, Started) and e.origin == "step_aside" for e in ic.notices("arm2")
        ),
        60.0,
    )
    ic.submit("arm2", move("b2", C21))
    ic.run(t_max=ic.now + 60.0)
    assert "b2" in ic.completed["arm2"]
    assert not [c for c in ic.completed["arm2"] if ":return:" in c], "no return first"
    assert not displaced(p.arm("arm2"))
    assert ic.invariant_failures == []


def test_no_dwell_or_task_marker_runs_at_a_displaced_pose(paper_cell) -> None:  # type: ignore[no-untyped-def]
    _p, ic = parked(paper_cell)
    run_until(ic, lambda: "a" in ic.completed["arm1"], 60.0)
    ic.submit("arm2", Dwell("d", 0.2))
    ic.submit("arm2", TaskEnd("e", "t"))
    ic.run(t_max=ic.now + 5.0)
    assert "d" not in ic.completed["arm2"], "a dwell ran at a displaced pose"
    assert not [e for e in ic.notices("arm2") if isinstance(e, TaskDone)]
    waits = [e for e in ic.notices("arm2") if isinstance(e, Waiting) and e.cmd_id == "d"]
    assert waits and "returning" in waits[0].reason and waits[0].blocked_by == ("arm1",)
    ic.submit("arm1", move("a2", C14))
    ic.run(t_max=ic.now + 60.0)
    done = ic.completed["arm2"]
    assert done.index("d") == len(done) - 1 and ":return:" in done[-2]
    assert [e.task for e in ic.notices("arm2") if isinstance(e, TaskDone)] == ["t"]
    assert ic.invariant_failures == []


@pytest.mark.parametrize("method", ["allocation", "lookahead", "timed"])
def test_every_method_that_steps_aside_returns_with_its_whole_sweep_reserved(  # type: ignore[no-untyped-def]
    paper_cell, method
) -> None:
    p, ic = parked(paper_cell, method)
    seen: list[bool] = []
    on_return_release(
        ic, p, lambda arm, sw: seen.append(bool(np.isin(sw.elements, p.reservation(arm)).all()))
    )
    run_until(ic, lambda: "a" in ic.completed["arm1"], 60.0)
    ic.submit("arm1", move("a2", C14))
    ic.run(t_max=ic.now + 60.0)
    assert seen == [True], f"{method}: one return, its whole sweep reserved at release"
    assert not displaced(p.arm("arm2"))


def test_an_unreachable_target_from_the_displaced_pose_is_reached_through_a_via_point(  # type: ignore[no-untyped-def]
    paper_cell, monkeypatch
) -> None:
    """The modelled path from where the step-aside left arm2 is made not to exist: the target
    is reached through the pose it was displaced from, not failed."""
    p, ic = parked(paper_cell)
    run_until(
        ic,
        lambda: any(isinstance(e, Displaced) for e in ic.notices("arm2")),
        60.0,
    )
    rec = p.arm("arm2")
    sweep = paper_cell.sweep
    blocked_from: list[bytes] = []

    def no_line(arm, q_start, X_target=None, q_target=None, **kw):  # type: ignore[no-untyped-def]
        if X_target is not None and np.asarray(q_start).tobytes() in blocked_from:
            raise PathError("branch flip on the tool line (test)")
        return sweep(arm, q_start, X_target=X_target, q_target=q_target, **kw)

    monkeypatch.setattr(paper_cell, "sweep", no_line)
    run_until(ic, lambda: rec.state != "BUSY", 60.0)
    assert displaced(rec) and rec.q is not None
    blocked_from.append(rec.q.tobytes())
    ic.submit("arm2", move("b2", C21))
    ic.run(t_max=ic.now + 60.0)
    ev = ic.notices("arm2")
    assert "b2" in ic.completed["arm2"], "failed although a via point serves it"
    via = [e for e in ev if isinstance(e, Started) and e.origin == "return" and e.cmd_id == "b2"]
    assert len(via) == 1
    assert ic.invariant_failures == []


def test_guarded_returns_with_its_whole_sweep_reserved_under_ground_truth(paper_cell) -> None:  # type: ignore[no-untyped-def]
    """``guarded`` (its holds need a real controller: the lockstep emulator) puts the arm back
    too, the return released on its whole sweep, and the arm ends where it was put."""
    from cospace.server.harness.lockstep_run import ProgramStep, run_programs

    returns: list[str] = []
    whole: list[bool] = []

    def on_action(act: Action, now: float) -> None:
        if isinstance(act, Release) and ":return:" in act.command.id:
            returns.append(act.command.id)

    def on_step(now: float, sim: object, planner: Planner) -> bool:
        rec = planner.arm("arm2")
        cmd = rec.inflight
        if cmd is not None and ":return:" in cmd.id and rec.progress == 0:
            sw = rec.inflight_sweep
            assert sw is not None
            whole.append(bool(np.isin(sw.elements, planner.reservation("arm2")).all()))
        return False

    programs = {
        "arm2": [ProgramStep(move("b", C22))],
        "arm1": [ProgramStep(move("a", C12)), ProgramStep(move("a2", C14))],
    }
    q0 = {"arm1": q_at(paper_cell, "arm1", C11), "arm2": q_at(paper_cell, "arm2", C21)}
    res = run_programs(
        paper_cell.config,
        paper_cell,
        make_method("guarded"),
        programs,
        q0,
        start_times={"arm2": 0.0, "arm1": 12.0},
        t_max=120.0,
        on_action=on_action,
        on_step=on_step,
    )
    assert res.completed and res.collisions == 0 and res.invariant_violations == 0
    assert res.step_asides >= 1 and len(returns) == 1
    assert whole and all(whole)
    assert res.displaced_at_end == []


def test_the_ground_truth_says_when_an_arm_ends_off_its_pose_and_who_took_it(paper_cell) -> None:  # type: ignore[no-untyped-def]
    """arm1 ends at C12, where arm2 was put and stepped aside from: arm2 cannot go back, and
    the run's ground truth says so (its pose is taken by arm1)."""
    from cospace.server.harness.lockstep_run import ProgramStep, run_programs

    programs = {"arm2": [ProgramStep(move("b", C22))], "arm1": [ProgramStep(move("a", C12))]}
    q0 = {"arm1": q_at(paper_cell, "arm1", C11), "arm2": q_at(paper_cell, "arm2", C21)}
    res = run_programs(
        paper_cell.config,
        paper_cell,
        make_method("allocation"),
        programs,
        q0,
        start_times={"arm2": 0.0, "arm1": 12.0},
        t_max=120.0,
    )
    assert res.completed and res.step_asides >= 1 and res.returns == 0
    assert len(res.displaced_at_end) == 1
    assert res.displaced_at_end[0].startswith("arm2 ")
    assert "taken by arm1" in res.displaced_at_end[0]


def test_an_arm_never_displaced_has_nothing_to_return_to(paper_cell) -> None:  # type: ignore[no-untyped-def]
    p = Planner(paper_cell, Allocation())
    p.feedback("arm1", q_at(paper_cell, "arm1", C11), 0.0)
    p.feedback("arm2", q_at(paper_cell, "arm2", C21), 0.0)
    assert not displaced(p.arm("arm1"))
    assert p.needed_sweep(p.arm("arm1")) is None


def test_a_return_blocked_by_a_standing_arm_goes_around_it_toward_home(paper_cell) -> None:  # type: ignore[no-untyped-def]
    """The line back is held by an arm that stands (waiting would never free it): the return
    takes a way of ``home_ways`` whose legs are all free; while the holder moves, it waits."""
    from cospace.server.core import put_back

    p = Planner(paper_cell, Allocation())
    p.feedback("arm1", q_at(paper_cell, "arm1", C11), 0.0)
    p.feedback("arm2", q_at(paper_cell, "arm2", C21), 0.0)
    rec = p.arm("arm1")
    rec.put_q = q_at(paper_cell, "arm1", C12)
    assert displaced(rec)
    direct = put_back.return_sweep(p, rec)
    assert direct is not None
    only_direct = np.empty(0, dtype=np.int64)
    for way in put_back.home_ways(p, rec):
        legs = put_back._legs(p, rec, way)
        if legs is None:
            continue
        used = np.unique(np.concatenate([leg.elements for leg in legs]))
        only_direct = np.setdiff1d(direct.elements, used)
        only_direct = only_direct[p.table.owner[only_direct] < 0]
        if only_direct.size:
            break
    assert only_direct.size, "no way around that misses part of the line back"
    p.table.reserve(1, only_direct)  # arm2 (standing, IDLE) holds part of the line back
    leg, blockers, exists = put_back.return_leg(p, rec)
    assert exists and blockers == () and leg is not None
    assert np.allclose(leg.q[-1], way[0]), "the first leg of the way around"
    # the holder is moving: its space frees as it goes, no way around is taken
    p.arm("arm2").state = "BUSY"
    rec.return_via_tried = None
    leg, blockers, _exists = put_back.return_leg(p, rec)
    assert blockers == (1,) and leg is direct


def test_a_tool_line_step_aside_is_retraced_when_no_joint_line_leads_back(  # type: ignore[no-untyped-def]
    paper_cell, monkeypatch
) -> None:
    """arm2 steps aside on its tool line; every joint line from there (the line back, the ways
    toward home, sampled poses) is made to leave its workspace, as from a pose beside the
    other arm's external workspace (``verify random`` guarded seed 251252).  The way it came
    still leads back: the return retraces the step-aside on the tool line, instead of taking
    the displaced pose for its own."""
    from cospace.server.core.cell_model import OutOfWorkspace

    p, ic = parked(paper_cell)
    put = p.arm("arm2").put_q
    assert put is not None
    run_until(ic, lambda: any(isinstance(e, Displaced) for e in ic.notices("arm2")), 60.0)
    rec = p.arm("arm2")
    aside = rec.inflight_sweep
    assert aside is not None and aside.model == "linear", "the step-aside goes on the tool line"
    sweep = paper_cell.sweep

    def no_joint_line(arm, q_start, X_target=None, q_target=None, **kw):  # type: ignore[no-untyped-def]
        if arm == 1 and kw.get("joint_line") and kw.get("refine_ends"):
            raise OutOfWorkspace("reaches into the external workspace of 'arm1' (test)")
        return sweep(arm, q_start, X_target=X_target, q_target=q_target, **kw)

    monkeypatch.setattr(paper_cell, "sweep", no_joint_line)
    run_until(ic, lambda: "a" in ic.completed["arm1"], 60.0)
    ic.submit("arm1", move("a2", C14))
    models: list[str] = []
    on_return_release(ic, p, lambda arm, sw: models.append(sw.model))
    ic.run(t_max=ic.now + 60.0)
    assert models == ["linear"], "one return, back along the step-aside's tool line"
    assert [e for e in ic.notices("arm2") if isinstance(e, Returned)]
    assert float(np.max(np.abs(ic.q["arm2"] - put))) < 1e-6, "back where it was put"
    assert not displaced(rec)
    assert ic.invariant_failures == []


def test_a_return_closed_toward_home_goes_through_sampled_poses(paper_cell) -> None:  # type: ignore[no-untyped-def]
    """The line back and every way of ``home_ways`` meet what a standing arm holds, as beside
    an arm that came to stand next to the put pose (``verify random`` guarded seeds 251347,
    251394): the return goes through sampled joint poses whose lines are free, follows that
    way leg by leg, and ends at the put pose."""
    from cospace.server.core import put_back

    p = Planner(paper_cell, Allocation())
    p.feedback("arm1", q_at(paper_cell, "arm1", C11), 0.0)
    p.feedback("arm2", q_at(paper_cell, "arm2", C21), 0.0)
    rec = p.arm("arm1")
    rec.put_q = q_at(paper_cell, "arm1", C12)
    assert displaced(rec) and rec.q is not None
    direct = put_back.return_sweep(p, rec)
    assert direct is not None
    closed = [direct.elements]
    for way in put_back.home_ways(p, rec):
        legs = put_back._legs(p, rec, way)
        if legs is not None:
            closed.append(np.unique(np.concatenate([leg.elements for leg in legs])))
    # a sampled pose whose two lines miss part of every one of those ways: arm2 (standing,
    # IDLE) is made to hold just those parts
    hold = None
    for v in put_back.way_samples(p, rec):
        legs = put_back._way_legs(p, rec, [(v, False), (rec.put_q, False)])
        if legs is None:
            continue
        used = np.unique(np.concatenate([leg.elements for leg in legs]))
        parts = [np.setdiff1d(c, used) for c in closed]
        parts = [x[p.table.owner[x] < 0] for x in parts]
        if all(x.size for x in parts):
            hold = np.unique(np.concatenate(parts))
            break
    assert hold is not None, "no sampled pose misses part of every way"
    p.table.reserve(1, hold)
    leg, blockers, exists = put_back.return_leg(p, rec)
    assert exists and blockers == () and leg is not None, "no way found around arm2"
    assert rec.return_way is not None and len(rec.return_way) in (2, 3)
    assert np.allclose(rec.return_way[-1][0], rec.put_q)
    assert not p.table.blockers(0, leg.elements)
    # the way is followed leg by leg, each leg released whole, to the put pose
    way = list(rec.return_way)
    ends: list[np.ndarray] = []
    acts = p._dispatch(0.0)
    for t in range(1, 5):
        if rec.inflight is None:
            break
        assert any(isinstance(a, Release) for a in acts)
        sw = rec.inflight_sweep
        assert sw is not None and bool(np.isin(sw.elements, p.reservation("arm1")).all())
        ends.append(sw.q[-1].copy())
        acts = p.motion_done("arm1", rec.inflight.id, float(t))
    assert len(ends) == len(way) and all(
        np.allclose(e, v) for e, (v, _tool) in zip(ends, way, strict=True)
    )
    assert not displaced(rec), "back at the put pose"
    assert p.stats.returns == len(way)
    assert [e for e in p.events_for(acts, "arm1") if isinstance(e, Returned)]
