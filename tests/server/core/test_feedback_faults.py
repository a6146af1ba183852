"""Planner rules for faulty feedback: frozen reports and reports that arrive after a completion.

- Frozen feedback (the same q with fresh sequence numbers) while a released motion should be
  moving counts as stale: ``Fault(stale_feedback)`` within ``stale_after`` of the last change,
  that arm's releases held, repeats of the frozen value ignored, the first changed report
  ends it.
- A report measured before the last ``motion_done`` / ``motion_failed`` (its ``seq`` not above
  the completion's) is never used as the arm's position.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import Dwell, PtpMove
from cospace.protocol.planner_events import Fault
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core.actions import Action, Release
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import Allocation
from cospace.server.core.planner import Planner
from tests.server.core.conftest import q_at

FloatArray = npt.NDArray[np.float64]

C11 = (300.0, -250.0, 330.0, 0.0, 0.0, 0.0)
C12 = (350.0, 0.0, 200.0, 0.0, 0.0, 0.0)
C21 = (300.0, 250.0, 330.0, 0.0, 0.0, 0.0)
PERIOD = 0.05
"""Feedback period (s) the tests use."""


class Feeder:
    """Feeds both arms' reports with rising sequence numbers and records every action."""

    def __init__(self, cell: CellModel) -> None:
        self.p = Planner(cell, Allocation())
        self.seq = {"arm1": 0, "arm2": 0}
        self.q2 = q_at(cell, "arm2", C21)
        self.actions: list[Action] = []
        self.keep(self.p.feedback("arm1", q_at(cell, "arm1", C11), 0.0, seq=0))
        self.keep(self.p.feedback("arm2", self.q2, 0.0, seq=0))

    def keep(self, acts: list[Action]) -> list[Action]:
        self.actions.extend(acts)
        return acts

    def report(self, arm: str, q: FloatArray, now: float) -> list[Action]:
        self.seq[arm] += 1
        return self.keep(self.p.feedback(arm, q, now, seq=self.seq[arm]))

    def step(self, q1: FloatArray, now: float) -> list[Action]:
        """One feedback period: arm1 reports ``q1``, arm2 stands; then the planner ticks."""
        out = self.report("arm1", q1, now) + self.report("arm2", self.q2, now)
        return out + self.keep(self.p.tick(now))

    def faults(self, arm: str, code: str, active: bool = True) -> list[Fault]:
        return [
            e
            for e in self.p.events_for(self.actions, arm)
            if isinstance(e, Fault) and e.code == code and e.active == active
        ]


def released(acts: list[Action], arm: str) -> list[Release]:
    return [a for a in acts if isinstance(a, Release) and a.arm == arm]


def start_move(f: Feeder) -> tuple[str, FloatArray]:
    acts = f.keep(f.p.submit("arm1", PtpMove("a", X_WT=tool_pose_mm_deg(*C12)), 0.0))
    rel = released(acts, "arm1")
    assert rel, "the move should be released at once"
    sweep = f.p.arm("arm1").inflight_sweep
    assert sweep is not None and len(sweep.q) > 8
    return rel[0].command.id, sweep.q


def test_frozen_feedback_mid_motion_is_stale_within_the_bound(paper_cell: CellModel) -> None:
    f = Feeder(paper_cell)
    cmd_id, path = start_move(f)
    t = 0.0
    for j in range(1, 6):  # the arm moves along its path
        t = round(t + PERIOD, 6)
        f.step(path[j], t)
    t_last_change = t
    frozen = path[5]
    stale_after = f.p.stale_after
    while t < t_last_change + stale_after + 0.5 and not f.faults("arm1", "stale_feedback"):
        t = round(t + 0.01, 6)
        if round(t / PERIOD, 6).is_integer():
            f.report("arm1", frozen, t)  # fresh seq, same q: the link keeps delivering
            f.report("arm2", f.q2, t)
        f.keep(f.p.tick(t))
    faults = f.faults("arm1", "stale_feedback")
    assert faults, "frozen feedback during a motion was not noticed"
    assert "frozen" in faults[0].reason
    assert t_last_change + stale_after < t <= t_last_change + stale_after + 0.011
    assert f.p.arm("arm1").stale and not f.p.arm("arm2").stale
    # the motion completes while the reports stay frozen: the next command waits ...
    f.keep(f.p.submit("arm1", Dwell("d", 0.1), t))
    acts = f.keep(f.p.motion_done("arm1", cmd_id, t + 0.01, seq=f.seq["arm1"]))
    assert not released(acts, "arm1"), "released for an arm whose feedback is frozen"
    # ... the frozen value is ignored: no left_reservation although it is mid-path ...
    for k in range(1, 4):
        f.report("arm1", frozen, t + 0.01 + k * PERIOD)
    assert not f.faults("arm1", "left_reservation")
    assert f.p.holding_all() is None, "a frozen arm must not stop the other arms"
    # ... and the first report that differs (the arm at its end) ends the freeze
    acts = f.report("arm1", path[-1], t + 0.3)
    assert f.faults("arm1", "stale_feedback", active=False)
    assert [r.for_cmd for r in released(acts, "arm1")] == ["d"]


def test_frozen_before_the_motion_starts_is_stale_too(paper_cell: CellModel) -> None:
    """No change at all since the release, past the controller's overhead: stale."""
    f = Feeder(paper_cell)
    _cmd, path = start_move(f)
    t, bound = 0.0, f.p.expect_still + f.p.stale_after
    while t < bound + 0.5 and not f.faults("arm1", "stale_feedback"):
        t = round(t + PERIOD, 6)
        f.step(path[0], t)
    assert f.faults("arm1", "stale_feedback")
    assert bound < t <= bound + PERIOD + 1e-9


def test_standing_at_the_end_of_the_path_is_no_freeze(paper_cell: CellModel) -> None:
    """Reports that stop at the target while the controller has not said done yet."""
    f = Feeder(paper_cell)
    _cmd, path = start_move(f)
    t = 0.0
    for j in range(1, len(path)):
        t = round(t + PERIOD, 6)
        f.step(path[j], t)
    for _ in range(round(3 * f.p.stale_after / PERIOD)):
        t = round(t + PERIOD, 6)
        f.step(path[-1], t)
    assert not f.faults("arm1", "stale_feedback")


def test_reports_measured_before_done_are_ignored(paper_cell: CellModel) -> None:
    """A slow link delivers mid-motion reports after the done: they must not count."""
    f = Feeder(paper_cell)
    cmd_id, path = start_move(f)
    f.step(path[1], 0.05)
    seq_before_done = f.seq["arm1"] + 3  # three reports measured but still on the way
    f.keep(f.p.motion_done("arm1", cmd_id, 0.2, seq=seq_before_done))
    held = f.p.reservation("arm1").copy()
    for k, j in enumerate((2, 3, 4), start=1):  # the late ones arrive now
        f.seq["arm1"] = seq_before_done - 3 + k
        f.keep(f.p.feedback("arm1", path[j], 0.2 + k * 0.01, seq=f.seq["arm1"]))
    assert not f.faults("arm1", "left_reservation")
    assert np.array_equal(f.p.reservation("arm1"), held)
    assert f.p.arm("arm1").t_feedback == 0.23, "superseded reports still show the link alive"
    # the same late report without the completion's seq is taken as the position: a fault
    g = Feeder(paper_cell)
    cmd_id, path = start_move(g)
    g.step(path[1], 0.05)
    g.keep(g.p.motion_done("arm1", cmd_id, 0.2))
    g.report("arm1", path[2], 0.21)
    assert g.faults("arm1", "left_reservation"), "control case: the rule is what prevents it"


def test_reports_measured_before_a_failure_do_not_give_the_position(
    paper_cell: CellModel,
) -> None:
    """After a failure the position is unknown until a report measured *after* it arrives."""
    f = Feeder(paper_cell)
    cmd_id, path = start_move(f)
    f.step(path[3], 0.05)
    fail_seq = f.seq["arm1"] + 2
    f.keep(f.p.motion_failed("arm1", cmd_id, "stopped", 0.1, seq=fail_seq))
    f.seq["arm1"] = fail_seq
    f.keep(f.p.feedback("arm1", path[4], 0.11, seq=fail_seq))  # measured before the failure
    assert f.p.arm("arm1").q is None, "an old report re-established the position"
    f.report("arm1", path[6], 0.15)  # measured after it
    assert f.p.arm("arm1").q is not None


def test_an_arm_that_leaves_its_reservation_is_stopped_not_only_the_others_held(
    paper_cell: CellModel,
) -> None:
    """``left_reservation``: the straying arm gets a Stop (it must not go on into space it
    has not reserved); the other arms are held by the cell-wide fault, and not stopped."""
    from cospace.server.core.actions import Stop

    f = Feeder(paper_cell)
    _cmd_id, path = start_move(f)
    f.step(path[1], 0.05)
    stray = path[1] + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])  # far off its path
    out = f.report("arm1", stray, 0.1)
    assert [e for e in f.faults("arm1", "left_reservation")]
    stops = [a for a in out if isinstance(a, Stop)]
    assert [s.arm for s in stops] == ["arm1"]
    assert "fault" in f.p.holds_of(f.p.arm("arm2"), 0.1)


def test_an_arm_held_from_its_release_gets_time_to_start_when_the_hold_ends(
    paper_cell: CellModel,
) -> None:
    """A motion held (by the method) from its release for longer than ``stale_after``: when the
    hold ends, the watchdog counts from then as from a release — no frozen fault while the arm
    is given the time to start — and still fires if it then never moves."""
    f = Feeder(paper_cell)
    held_until = 3.0
    f.p.method.holds = lambda rec, now: rec.name == "arm1" and now < held_until  # type: ignore[method-assign]
    _cmd, path = start_move(f)
    t = 0.0
    while t < held_until + f.p.expect_still:
        t = round(t + PERIOD, 6)
        f.step(path[0], t)  # held: standing at the start
    assert not f.faults("arm1", "stale_feedback"), "frozen fired right after a hold ended"
    while t < held_until + f.p.expect_still + f.p.stale_after + 0.2:
        t = round(t + PERIOD, 6)
        f.step(path[0], t)
    assert f.faults("arm1", "stale_feedback"), "an arm that never starts after a hold is missed"
