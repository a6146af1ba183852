"""The lockstep run checks the planner's invariants against the true configurations at every
sampling step, not only at feedback reports: a breach lasting one 10 ms step is counted, at
its instant."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from cospace.protocol.commands import Dwell
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import make_method
from cospace.server.harness import lockstep_run
from cospace.server.harness.lockstep_run import ProgramStep, run_programs
from cospace.sim_backend.lockstep import LockstepSim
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
