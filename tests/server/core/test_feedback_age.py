"""The planner's feedback age: measured from the controller's clock (round trips and stamped
reports, ``Planner.clock_round_trip`` / ``feedback(..., t_controller=)``), a clock that
contradicts itself is a ``clock_mismatch`` fault, and a guarded arm whose age is unknown gets no
guarded release and is held."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cospace.clients.scenarios.table3 import table3_program
from cospace.deploy import PAPER_CELL
from cospace.protocol.planner_events import Fault
from cospace.robots.cell import CellConfig, load_cell
from cospace.server.core.actions import Action, Notify
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import Guarded
from cospace.server.core.planner import ArmRecord, Planner
from cospace.server.harness.apps import load_case
from cospace.server.harness.lockstep_run import RunResult, run_programs
from cospace.server.harness.scenario_setup import start_configuration
from cospace.sim_backend.realtime import InterruptibleController


@pytest.fixture(scope="module")
def paper() -> CellConfig:
    return load_cell(PAPER_CELL)


@pytest.fixture(scope="module")
def cell(paper: CellConfig) -> CellModel:
    return CellModel(paper)


def _planner(cell: CellModel) -> Planner:
    p = Planner(cell, Guarded())
    for arm in ("arm1", "arm2"):
        q = start_configuration(cell, arm, table3_program(arm)[0][1])
        p.feedback(arm, q, 0.0, seq=0)
    return p


def _faults(actions: list[Action]) -> list[Fault]:
    return [a.event for a in actions if isinstance(a, Notify) and isinstance(a.event, Fault)]


def test_the_age_is_measured_from_the_controllers_clock(cell: CellModel) -> None:
    p = _planner(cell)
    rec = p.arm("arm1")
    q = rec.q_report
    assert q is not None
    # unstamped reports: the declared bound (arrival + feedback_delay_s)
    assert p.feedback_age(rec, 0.5) == pytest.approx(0.5 + p.timing.feedback_delay_s)
    # a stamped report before any round trip: the offset is unknown, so is the age
    assert not _faults(p.feedback("arm1", q, 10.0, seq=1, t_controller=4.99))
    assert p.feedback_age(rec, 10.0) == math.inf
    # controller clock = planner clock - 5 s, measured within 2 ms
    assert not _faults(p.clock_round_trip("arm1", 10.0, 5.0, 10.002))
    assert not _faults(p.feedback("arm1", q, 11.05, seq=2, t_controller=6.0))
    # measured at 6.0 + 5.0 at the earliest; the bound widens 100 ppm since the round trip
    assert p.feedback_age(rec, 11.05) == pytest.approx(0.05 + 1.048e-4, abs=1e-9)
    # it grows while no report comes (and by the 100 ppm drift bound)
    assert p.feedback_age(rec, 12.05) == pytest.approx(1.05 + 2.048e-4, abs=1e-9)


def test_a_clock_that_contradicts_itself_is_a_fault_until_the_next_round_trip(
    cell: CellModel,
) -> None:
    p = _planner(cell)
    rec = p.arm("arm1")
    q = rec.q_report
    assert q is not None
    p.clock_round_trip("arm1", 10.0, 5.0, 10.002)
    # stamped 0.5 s in the future of what the bound allows: a clock step
    (fault,) = _faults(p.feedback("arm1", q, 11.0, seq=1, t_controller=6.5))
    assert fault.code == "clock_mismatch" and fault.active and "t:" in fault.reason
    assert p.feedback_age(rec, 11.0) == math.inf
    assert not _faults(p.feedback("arm1", q, 11.05, seq=2, t_controller=6.55))  # raised once
    assert p.feedback_age(rec, 11.05) == math.inf
    (cleared,) = _faults(p.clock_round_trip("arm1", 11.1, 6.6, 11.101))
    assert cleared.code == "clock_mismatch" and not cleared.active
    p.feedback("arm1", q, 11.15, seq=3, t_controller=6.64)
    assert math.isfinite(p.feedback_age(rec, 11.15))


def _handover(paper: CellConfig, cell: CellModel, **kw: float) -> RunResult:
    """The handover scenario (arm2 enters space arm1 is leaving) under ``guarded`` in lockstep;
    ``kw``: ``run_programs``' ``feedback_delay_s``."""
    case = load_case("handover")
    return run_programs(
        paper,
        cell,
        Guarded(),
        case.programs,
        case.q_start,
        start_times=case.start_times,
        t_max=case.t_max,
        **kw,
    )


def test_an_arm_with_unknown_feedback_age_is_held_and_gets_no_guarded_release(
    paper: CellConfig, cell: CellModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The handover scenario, where arm2 enters space arm1 leaves: with the measured age the
    guard releases it guarded; with every age unknown (no round trip ever measured) no motion
    is released guarded, and every command still ends, collision-free."""
    r = _handover(paper, cell)
    assert r.guarded_releases >= 1 and r.collisions == 0
    monkeypatch.setattr(Planner, "clock_round_trip", lambda self, *a: [])
    r = _handover(paper, cell)
    assert r.guarded_releases == 0
    assert r.collisions == 0 and r.invariant_violations == 0, r.first_violation
    assert r.completed and not r.failed


def test_reports_later_than_declared_are_guarded_by_their_measured_age(
    paper: CellConfig, cell: CellModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The link delays reports by 0.4 s while the cell declares a far smaller delay, and the
    controllers ignore their authorities (the planner's hold is the only channel): with the
    measured age the ground truth's stop-region check passes; with the declared bound the guard
    holds too late, and the ground truth says so (measured: 0 against 25-176 steps flagged at
    0.3-0.6 s)."""
    assert paper.timing.feedback_delay_s < 0.1
    monkeypatch.setattr(InterruptibleController, "authorize", lambda self, *a: None)

    def violations() -> int:
        return _handover(paper, cell, feedback_delay_s=0.4).invariant_violations

    assert violations() == 0

    def declared(self: Planner, rec: ArmRecord, now: float) -> float:
        t_seen = now if rec.t_feedback is None else rec.t_feedback
        return max(0.0, now - t_seen) + self.timing.feedback_delay_s

    monkeypatch.setattr(Planner, "feedback_age", declared)
    assert violations() > 0


def test_a_reordered_report_is_no_clock_fault(cell: CellModel) -> None:
    p = _planner(cell)
    q = p.arm("arm1").q_report
    assert q is not None
    p.clock_round_trip("arm1", 1.0, 1.0, 1.0)
    assert not _faults(p.feedback("arm1", q + 1e-3, 1.2, seq=5, t_controller=1.15))
    # measured earlier, arrived later: dropped by its number before its stamp is looked at
    assert not _faults(p.feedback("arm1", q, 1.25, seq=4, t_controller=1.1))
    assert np.allclose(p.arm("arm1").q_report, q + 1e-3)


def test_a_new_connection_measures_the_clock_afresh(cell: CellModel) -> None:
    """A controller restarted (its clock from 0 again) behind a restored link is no clock
    fault: the offset is measured again from the new connection's first round trip."""
    p = _planner(cell)
    rec = p.arm("arm1")
    p.clock_round_trip("arm1", 100.0, 95.0, 100.001)
    p.link_lost("arm1", 101.0)
    p.link_restored("arm1", 102.0)
    assert p.feedback_age(rec, 102.0) == math.inf  # measured, not declared, until a report
    assert not _faults(p.clock_round_trip("arm1", 102.0, 0.5, 102.001))
    assert not rec.clock_fault and rec.clock.known
