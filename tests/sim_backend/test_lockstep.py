"""The lockstep simulator: ground-truth collisions, clearance, feedback timing and faults,
the paper's T1, determinism and speed."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from cospace.clients.scenarios.table3 import table3_program
from cospace.protocol.commands import Dwell, PtpMove
from cospace.robots.cell import CellConfig
from cospace.robots.frames import tool_pose_mm_deg
from cospace.sim_backend.controller import EmulatedController
from cospace.sim_backend.lockstep import FeedbackFaults, LockstepSim
from cospace.sim_backend.sim_events import (
    CollisionEvent,
    ControllerEvent,
    Done,
    Failed,
    Feedback,
    SimEvent,
    event_key,
)

from .conftest import FloatArray, table3_pose


def send_table3(sim: LockstepSim, repeats: int = 2) -> None:
    for arm in sim.arms:
        for label, pose in table3_program(arm, repeats):
            sim.send(arm, PtpMove(label, X_WT=tool_pose_mm_deg(*pose), label=label), 0.0)


def of_type(events: list[SimEvent], kind: type) -> list[SimEvent]:
    return [e for e in events if isinstance(e, kind)]


def test_arms_commanded_into_each_other_collide(
    paper_cell: CellConfig, q_c11: dict[str, FloatArray]
) -> None:
    sim = LockstepSim(paper_cell, q_c11)
    sim.send("arm1", PtpMove("C12", X_WT=table3_pose("arm1", "C12")), 0.0)
    sim.send("arm2", PtpMove("C22", X_WT=table3_pose("arm2", "C22")), 0.0)
    events = sim.advance(6.0)
    hits = of_type(events, CollisionEvent)
    assert sim.stats.collisions >= 1
    assert len(hits) == sim.stats.collisions
    first = hits[0]
    assert isinstance(first, CollisionEvent)
    assert (first.arm_a, first.arm_b) == ("arm1", "arm2")
    assert 0.3 < first.t < 4.2 and first.depth > 0.0
    assert sim.stats.min_clearance_m < 0.0
    assert sim.stats.collision_steps > 0


ARM1_INTO_ARM2 = np.array([1.57, 0.2, 0.0, 0.0, 0.0, 0.0])
"""arm1 of the paper cell turned towards arm2 and leaning over (rad): its links overlap arm2
standing at home (all zero), ~70 mm deep."""


def one_step_away(
    monkeypatch: pytest.MonkeyPatch, ctrl: EmulatedController, k0: int, q_away: FloatArray
) -> None:
    """Make ``ctrl``'s arm stand at ``q_away`` (rad) at sampling instant ``k0`` only: it jumps
    there and back within one 10 ms step, between two feedback reports."""
    step = ctrl.step

    def stepped(k: int) -> list[ControllerEvent]:
        events = step(k)
        if k == k0:
            ctrl.q = np.array(q_away, dtype=np.float64)
        elif k == k0 + 1:
            ctrl.q = np.zeros(len(q_away))
        return events

    monkeypatch.setattr(ctrl, "step", stepped)


@pytest.mark.parametrize("k0", [101, 102, 103])
def test_a_collision_lasting_one_sampling_step_is_caught(
    paper_cell: CellConfig, monkeypatch: pytest.MonkeyPatch, k0: int
) -> None:
    """Ground truth looks at every sampling instant: an overlap lasting one 10 ms step, at any
    phase of the 50 ms feedback period, is one collision episode of one step, at that instant."""
    sim = LockstepSim(paper_cell)  # both arms at home, apart
    one_step_away(monkeypatch, sim.controllers["arm1"], k0, ARM1_INTO_ARM2)
    events = sim.advance(2.0)
    hits = of_type(events, CollisionEvent)
    assert sim.stats.collisions == 1 and sim.stats.collision_steps == 1
    assert len(hits) == 1 and hits[0].t == pytest.approx(k0 * sim.dt)
    assert sim.stats.min_clearance_t == pytest.approx(k0 * sim.dt)
    assert sim.stats.min_clearance_m < -0.05 and sim.stats.max_penetration_m > 0.05
    assert sim.clearance_now[("arm1", "arm2")] > 0.0  # back apart


def test_arms_far_apart_do_not_collide(
    paper_cell: CellConfig, q_c11: dict[str, FloatArray]
) -> None:
    sim = LockstepSim(paper_cell, q_c11)
    for arm, label in (("arm1", "C14"), ("arm2", "C24")):
        sim.send(arm, PtpMove(label, X_WT=table3_pose(arm, label)), 0.0)
    events = sim.advance(3.0)
    assert len(of_type(events, Done)) == 2
    assert sim.stats.collisions == 0
    assert of_type(events, CollisionEvent) == []
    assert 0.1 < sim.stats.min_clearance_m < 1.0
    assert sim.stats.pair_min_clearance_m[("arm1", "arm2")] == sim.stats.min_clearance_m


def test_table3_without_avoidance_takes_t1(
    paper_cell: CellConfig, q_c11: dict[str, FloatArray]
) -> None:
    """Paper Table 4: T1 = 23.6 s (8 moves, both arms starting at their first pose)."""
    sim = LockstepSim(paper_cell, q_c11)
    send_table3(sim)
    events = sim.advance(30.0)
    done = [e for e in events if isinstance(e, Done)]
    assert len(done) == 16
    assert max(e.t for e in done) == pytest.approx(23.6, abs=0.05)
    assert sim.stats.collisions >= 1  # Figure 15(a): without a planner they do collide


def test_feedback_period_and_delay(paper_cell: CellConfig, q_c11: dict[str, FloatArray]) -> None:
    sim = LockstepSim(paper_cell, q_c11, feedback_delay_s=0.013)
    sim.send("arm1", PtpMove("m", X_WT=table3_pose("arm1", "C14")), 0.0)
    events = sim.advance(1.0)
    fb = [e for e in of_type(events, Feedback) if isinstance(e, Feedback) and e.arm == "arm1"]
    measured = np.array([e.t_measured for e in fb])
    np.testing.assert_allclose(measured, np.arange(len(fb)) * 0.05, atol=1e-9)
    assert all(e.t_delivered == pytest.approx(e.t_measured + 0.013) for e in fb)
    assert max(e.t_delivered for e in fb) <= 1.0
    assert measured[-1] == pytest.approx(0.95)  # the 1.0 s sample is still on the link
    later = sim.advance(1.02)
    assert [e.t_measured for e in later if isinstance(e, Feedback)] == [1.0, 1.0]
    # the q reported is the q the controller had at the measurement instant
    sim2 = LockstepSim(paper_cell, q_c11)
    sim2.send("arm1", PtpMove("m", X_WT=table3_pose("arm1", "C14")), 0.0)
    sim2.advance(0.5)
    assert isinstance(fb[10], Feedback)
    np.testing.assert_array_equal(fb[10].q, sim2.q("arm1"))


def test_events_sorted_and_bounded_by_until(
    paper_cell: CellConfig, q_c11: dict[str, FloatArray]
) -> None:
    sim = LockstepSim(paper_cell, q_c11, feedback_delay_s=0.02)
    send_table3(sim, repeats=1)
    prev = -math.inf
    for until in np.arange(0.37, 14.0, 0.37):
        events = sim.advance(float(until))
        times = [e.time for e in events]
        assert times == sorted(times)
        assert all(prev < t <= until + 1e-9 for t in times)
        prev = float(until)


def test_same_inputs_same_events(paper_cell: CellConfig, q_c11: dict[str, FloatArray]) -> None:
    def run() -> list[tuple[object, ...]]:
        faults = FeedbackFaults(jitter_s=0.07, drop_fraction=0.2, duplicate_fraction=0.1, seed=3)
        sim = LockstepSim(paper_cell, q_c11, feedback_delay_s=0.01, faults=faults)
        send_table3(sim, repeats=1)
        return [event_key(e) for e in sim.advance(13.0)]

    assert run() == run()


def test_feedback_faults_drop_jitter_freeze(
    paper_cell: CellConfig, q_c11: dict[str, FloatArray]
) -> None:
    faults = FeedbackFaults(
        jitter_s=0.12, drop_fraction=0.25, freeze=(("arm1", 1.0, 2.0),), seed=11
    )
    sim = LockstepSim(paper_cell, q_c11, faults=faults)
    sim.send("arm1", PtpMove("m", X_WT=table3_pose("arm1", "C12")), 0.0)
    events = sim.advance(10.0)
    fb = [e for e in events if isinstance(e, Feedback)]
    stats = sim.stats
    assert stats.feedback_sent == 2 * 201  # every 50 ms from 0 to 10 s
    assert 0.15 < stats.feedback_dropped / stats.feedback_sent < 0.35
    delays = np.array([e.t_delivered - e.t_measured for e in fb])
    assert delays.min() >= 0.0 and delays.max() <= 0.12
    measured = [e.t_measured for e in fb if e.arm == "arm1"]
    assert measured != sorted(measured)  # jitter above the period reorders
    frozen = [e for e in fb if e.arm == "arm1" and 1.0 <= e.t_measured <= 2.0]
    assert len(frozen) > 5
    assert all(np.array_equal(e.q, frozen[0].q) for e in frozen)


def test_unreachable_target_reports_failed(
    paper_cell: CellConfig, q_c11: dict[str, FloatArray]
) -> None:
    sim = LockstepSim(paper_cell, q_c11)
    sim.send("arm2", PtpMove("far", X_WT=tool_pose_mm_deg(0, 1500, 300, 0, 0, 0)), 0.25)
    events = sim.advance(1.0)
    failed = of_type(events, Failed)
    assert len(failed) == 1
    assert isinstance(failed[0], Failed)
    assert failed[0].cmd_id == "far" and failed[0].t == pytest.approx(0.25)
    assert not sim.busy("arm2")
    np.testing.assert_array_equal(sim.q("arm2"), q_c11["arm2"])


def test_usage_errors(paper_cell: CellConfig, q_c11: dict[str, FloatArray]) -> None:
    sim = LockstepSim(paper_cell, q_c11)
    sim.advance(1.0)
    with pytest.raises(ValueError, match="before the last simulated instant"):
        sim.send("arm1", Dwell("d", 1.0), 0.5)
    with pytest.raises(KeyError):
        sim.send("arm9", Dwell("d", 1.0), 1.0)
    with pytest.raises(ValueError, match="unknown arms"):
        LockstepSim(paper_cell, {"arm9": np.zeros(6)})
    sim.send("arm1", Dwell("d", 1.0), 1.0)
    assert sim.busy("arm1") and not sim.busy("arm2")


def test_forty_seconds_of_two_arms_run_fast(
    paper_cell: CellConfig, q_c11: dict[str, FloatArray]
) -> None:
    sim = LockstepSim(paper_cell, q_c11)
    for arm in sim.arms:
        for label, pose in table3_program(arm, 4):  # ~47 s of motion each
            sim.send(arm, PtpMove(label, X_WT=tool_pose_mm_deg(*pose), label=label), 0.0)
    wall = time.perf_counter()
    sim.advance(40.0)
    wall = time.perf_counter() - wall
    assert sim.stats.steps == 4001
    assert sim.busy("arm1") and sim.busy("arm2")
    print(f"40 s of two arms: {wall:.3f} s wall, {40.0 / wall:.0f}x real time")
    assert wall < 4.0
