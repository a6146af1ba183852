"""The step-aside search beyond one move (``methods.step_aside``): sampled poses ordered by what
their line would cross, two-move plans; and the record an unresolved deadlock leaves."""

from __future__ import annotations

import numpy as np

from cospace.protocol.commands import PtpMove
from cospace.protocol.planner_events import Displaced, Failed
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core.methods import Allocation
from cospace.server.core.methods.step_aside import StepAsideSearch
from cospace.server.core.planner import Planner
from tests.server.core.conftest import q_at
from tests.server.core.ideal_controller import IdealCell

C11 = (300.0, -250.0, 330.0, 0.0, 0.0, 0.0)
C12 = (350.0, 0.0, 200.0, 0.0, 0.0, 0.0)
C21 = (300.0, 250.0, 330.0, 0.0, 0.0, 0.0)
C22 = (350.0, 0.0, 200.0, 0.0, 0.0, 0.0)


def move(cid: str, pose: tuple[float, ...]) -> PtpMove:
    return PtpMove(cid, X_WT=tool_pose_mm_deg(*pose))


def parked(cell):  # type: ignore[no-untyped-def]
    p = Planner(cell, Allocation())
    q = {"arm1": q_at(cell, "arm1", C11), "arm2": q_at(cell, "arm2", C21)}
    ic = IdealCell(cell, p, q)
    ic.start()
    ic.submit("arm2", move("b", C22))
    ic.run(t_max=20.0)
    ic.submit("arm1", move("a", C12))
    return p, ic


def test_crossing_counts_what_other_arms_hold_along_a_line(paper_cell) -> None:  # type: ignore[no-untyped-def]
    p = Planner(paper_cell, Allocation())
    q1 = q_at(paper_cell, "arm1", C11)
    q2 = q_at(paper_cell, "arm2", C21)
    p.feedback("arm1", q1, 0.0)
    p.feedback("arm2", q2, 0.0)
    search = StepAsideSearch(p)
    target = q_at(paper_cell, "arm2", C22)
    before = search.crossing(1, q2, np.stack([target, q2]))
    p.table.reserve(0, paper_cell.occupancy(1, target))  # arm1 holds where arm2 would go
    after = search.crossing(1, q2, np.stack([target, q2]))
    assert before[0] == 0 and after[0] > 0, "the line into arm1's elements crosses them"
    assert after[1] == 0, "standing still crosses nothing"


def test_a_two_move_plan_resolves_a_deadlock_no_single_move_does(  # type: ignore[no-untyped-def]
    paper_cell, monkeypatch
) -> None:
    """With every one-move way out disabled, the search finds a free move to a sampled pose
    from which a free move frees the waiter's way, and makes the second move next."""
    monkeypatch.setattr(StepAsideSearch, "_axis_candidates", lambda self, arm, need: [])
    monkeypatch.setattr(StepAsideSearch, "_toward_home", lambda self, arm, need: None)
    monkeypatch.setattr(StepAsideSearch, "_sampled_pose", lambda self, arm, need: None)
    monkeypatch.setattr(StepAsideSearch, "retreat", lambda self, b, w, n: None)
    _p, ic = parked(paper_cell)
    ic.run(t_max=80.0)
    assert "a" in ic.completed["arm1"], "the two-move plan should have freed arm1's way"
    assert not [e for e in ic.notices("arm1") if isinstance(e, Failed)]
    asides = [c for c in ic.completed["arm2"] if ":step_aside:" in c]
    assert len(asides) >= 2, "two moves"
    assert len([e for e in ic.notices("arm2") if isinstance(e, Displaced)]) == len(asides)
    assert ic.invariant_failures == []


def disable_search(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Every way out of the step-aside search off: the parked deadlock stays unresolved."""
    monkeypatch.setattr(StepAsideSearch, "_axis_candidates", lambda self, arm, need: [])
    monkeypatch.setattr(StepAsideSearch, "_toward_home", lambda self, arm, need: None)
    monkeypatch.setattr(StepAsideSearch, "_sampled_pose", lambda self, arm, need: None)
    monkeypatch.setattr(StepAsideSearch, "_two_moves", lambda self, arm, need: None)
    monkeypatch.setattr(StepAsideSearch, "retreat", lambda self, b, w, n: None)


def test_without_two_move_plans_the_same_deadlock_fails(  # type: ignore[no-untyped-def]
    paper_cell, monkeypatch
) -> None:
    disable_search(monkeypatch)
    p, ic = parked(paper_cell)
    ic.run(t_max=80.0)
    failed = [e for e in ic.notices("arm1") if isinstance(e, Failed)]
    assert [e.code for e in failed] == ["deadlock"]
    method = p.method
    assert isinstance(method, Allocation) and len(method.deadlock_log) == 1
    rec = method.deadlock_log[0]
    assert rec.blocker == 1 and rec.waiters == (0,) and rec.need.size > 0
    assert rec.q[1] is not None and rec.owner.shape == p.table.owner.shape


def test_between_the_two_moves_the_arm_does_not_return(  # type: ignore[no-untyped-def]
    paper_cell, monkeypatch
) -> None:
    """While arm2 stands at the first pose of its two-move plan and arm1 still waits, arm2's
    return to its put pose waits: the second move comes first (``Method.keeps_aside``)."""
    monkeypatch.setattr(StepAsideSearch, "_axis_candidates", lambda self, arm, need: [])
    monkeypatch.setattr(StepAsideSearch, "_toward_home", lambda self, arm, need: None)
    monkeypatch.setattr(StepAsideSearch, "_sampled_pose", lambda self, arm, need: None)
    monkeypatch.setattr(StepAsideSearch, "retreat", lambda self, b, w, n: None)
    _p, ic = parked(paper_cell)
    kept: list[bool] = []
    real = Allocation.keeps_aside

    def watched(self, arm):  # type: ignore[no-untyped-def]
        got = real(self, arm)
        kept.append(got)
        return got

    monkeypatch.setattr(Allocation, "keeps_aside", watched)
    ic.run(t_max=80.0)
    assert "a" in ic.completed["arm1"]
    moves = [c for c in ic.completed["arm2"] if ":step_aside:" in c or ":return:" in c]
    first = moves.index(next(c for c in moves if ":step_aside:" in c))
    assert ":step_aside:" in moves[first + 1], f"the second move comes next, not a return: {moves}"
    assert True in kept, "the return was asked for between the two moves, and kept waiting"
    assert kept[-1] is False, "once nobody waits the arm may return"
    assert ic.invariant_failures == []


def test_paper_seed_1040_no_longer_fails_in_a_deadlock(paper_cell) -> None:  # type: ignore[no-untyped-def]
    """verify seed 1040 (allocation): arm1 made the first move of a two-move step-aside, went
    straight back to its put pose, and repeated that six times until arm2's command failed."""
    from cospace.server.harness.verify import verify_random

    rep = verify_random(paper_cell.config, 1, 1040, method="allocation", cell=paper_cell)
    assert rep.deadlock_failures == 0 and rep.failed_commands == 0
    assert rep.collisions == 0 and rep.invariant_violations == 0 and rep.stalls == 0


def test_an_arm_with_a_command_queued_is_not_kept_aside(paper_cell) -> None:  # type: ignore[no-untyped-def]
    """Kept aside only with nothing queued: a queued marker or dwell is served by the return,
    and an arm waiting in WAIT for it is not one the deadlock check finds idle."""
    from cospace.protocol.commands import Dwell

    p = Planner(paper_cell, Allocation())
    p.feedback("arm1", q_at(paper_cell, "arm1", C11), 0.0)
    p.feedback("arm2", q_at(paper_cell, "arm2", C21), 0.0)
    method = p.method
    assert isinstance(method, Allocation)
    assert method.keeps_aside(1) is False  # no two-move plan
    method.search.next_move[1] = q_at(paper_cell, "arm2", C22)
    assert method.keeps_aside(1) is False  # nobody waits
    p.arms[0].state = "WAIT"
    assert method.keeps_aside(1) is True
    p.arms[1].queue.append((Dwell("d", 0.5), 0.0))
    assert method.keeps_aside(1) is False
