"""The lockstep run checks the planner's invariants against the true configurations at every
sampling step, not only at feedback reports: a breach lasting one 10 ms step is counted, at
its instant; the guarded stop-region check gives the exact check's answer at every step."""

from __future__ import annotations

import tomllib
from typing import Any

import numpy as np
import pytest

from cospace.deploy import PAPER_CELL
from cospace.protocol.commands import Dwell
from cospace.robots.cell import parse_cell
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import Guarded, make_method
from cospace.server.core.planner import Planner
from cospace.server.harness import lockstep_run
from cospace.server.harness.apps import load_case
from cospace.server.harness.lockstep_run import (
    OVERRUN_TOLERANCE,
    STOP_REGION_STRIDE,
    ProgramStep,
    _GuardTruth,
    run_programs,
)
from cospace.sim_backend.lockstep import LockstepSim
from cospace.sim_backend.realtime import RealtimeSim
from cospace.sim_backend.sim_events import ControllerEvent

ARM2_INTO_COMMON = np.array([-1.0, 0.3, 0.0, 0.0, 0.0, 0.0])
"""arm2 of the paper cell turned towards arm1 and leaning into the common workspace (rad):
hundreds of elements it does not hold when it rests at home (all zero), clear of arm1."""


@pytest.mark.parametrize("k0", [201, 202, 203])
def test_a_reservation_breach_lasting_one_sampling_step_is_caught(
    paper_cell: CellModel, monkeypatch: pytest.MonkeyPatch, k0: int
) -> None:
    """arm2, idle at home, stands outside its reservation at instant ``k0`` only (none of them
    a feedback instant: the planner never sees it), while arm1 dwells: one violation, then."""

    class OneStepAway(LockstepSim):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            ctrl = self.controllers["arm2"]
            step = ctrl.step

            def stepped(k: int) -> list[ControllerEvent]:
                events = step(k)
                if k == k0:
                    ctrl.q = ARM2_INTO_COMMON.copy()
                elif k == k0 + 1:
                    ctrl.q = np.zeros(6)
                return events

            monkeypatch.setattr(ctrl, "step", stepped)

    monkeypatch.setattr(lockstep_run, "LockstepSim", OneStepAway)
    config = paper_cell.config
    assert k0 % round(config.timing.feedback_period_s / config.timing.sampling_period_s)
    res = run_programs(
        config,
        paper_cell,
        make_method("allocation"),
        {"arm1": [ProgramStep(Dwell("d", 3.0))], "arm2": []},
        {},
        t_max=20.0,
    )
    assert res.completed and res.collisions == 0 and res.failed == []
    assert res.invariant_violations == 1
    t0 = k0 * config.timing.sampling_period_s
    assert res.first_violation.startswith(f"t={t0:.2f}s: arm2: ")
    assert "outside its reservation" in res.first_violation


def _exact_guard_truth(
    sim: RealtimeSim, cell: CellModel, planner: Planner, now: float
) -> list[str]:
    """The guarded basis against ground truth the plain way: the exact occupancy of every
    :data:`STOP_REGION_STRIDE`-th sample of each stop region and of its last one."""
    out: list[str] = []
    for name, ctrl in sim.arm_controllers.items():
        over = ctrl.authority_overrun()
        if over > OVERRUN_TOLERANCE:
            out.append(f"{name} {over * 1000:.2f} mm past its movement authority")
        if not planner.method.holds(planner.arm(name), now):
            continue
        region = ctrl.stop_region()
        if len(region) <= 1:
            continue
        arm = cell.arm_index(name)
        picks = list(range(0, len(region), STOP_REGION_STRIDE))
        if picks[-1] != len(region) - 1:
            picks.append(len(region) - 1)
        for i in picks:
            if not planner.table.contains(arm, cell.occupancy(arm, region[i])):
                out.append(f"{name}'s true stop region leaves its reservation")
                break
    return out


def test_the_anchored_stop_region_check_answers_as_the_exact_one_at_every_step() -> None:
    """Handover (the guard holds the entering arm) on a cell whose controllers hold 0.5 s late
    against the 0.1 s declared: at every sampling step the run's stop-region check says what
    the exact check says, on the steps where the stop region leaves the reservation too."""
    data = tomllib.loads(PAPER_CELL.read_text(encoding="utf-8"))
    for arm in data["arms"]:
        arm["emulated_stop"] = {**arm["stop"], "hold_latency_s": 0.5}
    config = parse_cell(data, "paper-slow-hold")
    cell = CellModel(config)
    case = load_case("handover")
    checked = _GuardTruth(cell)
    steps: list[bool] = []  # per step checked: whether it found a violation

    def on_step(now: float, sim: LockstepSim, planner: Planner) -> bool:
        assert isinstance(sim, RealtimeSim)
        got = checked(sim, planner, now)
        assert got == _exact_guard_truth(sim, cell, planner, now), f"t={now:.2f}s"
        steps.append(bool(got))
        return False

    res = run_programs(
        config,
        cell,
        Guarded(),
        case.programs,
        case.q_start,
        start_times=case.start_times,
        t_max=case.t_max,
        on_step=on_step,
    )
    assert res.invariant_violations > 0 and res.collisions == 0
    assert "true stop region leaves its reservation" in res.first_violation
    assert 0 < sum(steps) < len(steps)
