"""Hypothesis stateful test: random submits, feedback (delayed, repeated, reordered) and
completions for 2 and 3 arms; after every step reservations of different arms are disjoint and
each arm's true occupancy lies inside its own reservation."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from cospace.protocol.commands import Dwell, Gripper, PtpMove
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import Allocation
from cospace.server.core.planner import Planner
from tests.server.core.conftest import SEED_Q
from tests.server.core.ideal_controller import IdealCell

# Targets per arm name, paper notation (mm, deg), in both arms' reach and mostly in the CWS.
TARGETS: dict[str, list[tuple[float, float, float, float, float, float]]] = {
    "arm1": [
        (300, -250, 330, 0, 0, 0),
        (350, 0, 200, 0, 0, 0),
        (350, 51, 200, 0, 0, 0),
        (400, -250, 330, 0, 0, 0),
        (300, -60, 250, 0, 0, 0),
        (420, 40, 300, 0, 0, 0),
        (250, -120, 150, 0, 0, 0),
    ],
    "arm2": [
        (300, 250, 330, 0, 0, 0),
        (350, 0, 200, 0, 0, 0),
        (350, -51, 200, 0, 0, 0),
        (400, 250, 330, 0, 0, 0),
        (300, 60, 250, 0, 0, 0),
        (420, -40, 300, 0, 0, 0),
        (250, 120, 150, 0, 0, 0),
    ],
    "arm3": [
        (600, 0, 250, 0, 0, 0),
        (450, 0, 200, 0, 0, 0),
        (500, 80, 300, 0, 0, 0),
        (500, -80, 300, 0, 0, 0),
        (700, 0, 330, 0, 0, 0),
    ],
}


def start_q(cell: CellModel, arm: str) -> np.ndarray:
    kin = cell.arms[cell.arm_index(arm)].kin
    res = kin.ik(tool_pose_mm_deg(*TARGETS[arm][0]), SEED_Q)
    assert res.q is not None
    return res.q


class PlannerMachine(RuleBasedStateMachine):
    cell: ClassVar[CellModel]
    arm_names: ClassVar[tuple[str, ...]]

    @initialize(delay=st.sampled_from([0.0, 0.05, 0.2]))
    def setup(self, delay: float) -> None:
        self.planner = Planner(self.cell, Allocation())
        q = {a: start_q(self.cell, a) for a in self.arm_names}
        self.ic = IdealCell(self.cell, self.planner, q, feedback_delay=delay)
        self.ic.start()
        self.n = 0
        self.history: dict[str, list[np.ndarray]] = {a: [q[a].copy()] for a in self.arm_names}

    @rule(arm=st.integers(0, 2), pose=st.integers(0, 6))
    def submit_move(self, arm: int, pose: int) -> None:
        name = self.arm_names[arm % len(self.arm_names)]
        poses = TARGETS[name]
        self.n += 1
        self.ic.submit(
            name, PtpMove(f"m{self.n}", X_WT=tool_pose_mm_deg(*poses[pose % len(poses)]))
        )

    @rule(arm=st.integers(0, 2), kind=st.sampled_from(["grip", "dwell"]))
    def submit_other(self, arm: int, kind: str) -> None:
        name = self.arm_names[arm % len(self.arm_names)]
        self.n += 1
        cmd = (
            Gripper(f"g{self.n}", close=True, duration=0.3)
            if kind == "grip"
            else Dwell(f"d{self.n}", 0.2)
        )
        self.ic.submit(name, cmd)

    @rule(steps=st.integers(1, 120))
    def advance(self, steps: int) -> None:
        for _ in range(steps):
            self.ic.step(0.02)
            for a in self.arm_names:
                self.history[a].append(self.ic.q[a].copy())

    @rule(arm=st.integers(0, 2), back=st.integers(1, 50))
    def old_feedback_without_seq(self, arm: int, back: int) -> None:
        """A repeated report of the arm's *current* position (no sequence number)."""
        name = self.arm_names[arm % len(self.arm_names)]
        self.ic._handle(self.planner.feedback(name, self.ic.q[name].copy(), self.ic.now))

    @rule(arm=st.integers(0, 2), back=st.integers(1, 50))
    def reordered_feedback(self, arm: int, back: int) -> None:
        """An old report arriving late, with its (old) sequence number: must be ignored."""
        name = self.arm_names[arm % len(self.arm_names)]
        h = self.history[name]
        q = h[max(0, len(h) - 1 - back)]
        self.ic._handle(self.planner.feedback(name, q, self.ic.now, seq=0))

    @invariant()
    def disjoint_and_inside(self) -> None:
        if not hasattr(self, "planner"):
            return
        owner = self.planner.table.owner
        held = [set(self.planner.reservation(a).tolist()) for a in self.arm_names]
        for i, name in enumerate(self.arm_names):  # the per-arm index matches the owner array
            index = self.planner.arm(name).index
            assert held[i] == set(np.flatnonzero(owner == index).tolist())
        for i in range(len(held)):
            for j in range(i + 1, len(held)):
                assert not (held[i] & held[j])
        problems = self.planner.check_invariants(self.ic.q)
        assert problems == [], problems
        assert self.ic.invariant_failures == []
        assert owner.dtype == np.int16


def _run(cell: CellModel, names: tuple[str, ...], examples: int) -> None:
    machine = type(f"M{len(names)}", (PlannerMachine,), {"cell": cell, "arm_names": names})
    machine.TestCase.settings = settings(
        max_examples=examples,
        stateful_step_count=25,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )
    machine.TestCase().runTest()


def test_two_arms_random_operation(paper_cell: CellModel) -> None:
    _run(paper_cell, ("arm1", "arm2"), examples=12)


def test_three_arms_random_operation(three_arm_cell: CellModel) -> None:
    _run(three_arm_cell, ("arm1", "arm2", "arm3"), examples=6)
