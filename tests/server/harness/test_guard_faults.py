"""The guarded basis' fault rows of ``cospace verify faults`` (``guard_faults``).

Each injection is checked on a random scenario in which it happens (seed 9 of the paper cell:
arm1 enters space arm2 is leaving at 6.06 s; seed 25: the guard holds a moving arm), against
the emulator's ground truth: what the fault does to the controller, and that the promises hold.
"""

from __future__ import annotations

import pytest

from cospace.deploy import PAPER_CELL
from cospace.robots.cell import CellConfig, load_cell
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import Guarded
from cospace.server.core.planner import Planner
from cospace.server.harness.faults import (
    FaultSpec,
    all_kept,
    default_specs,
    fault_matrix,
    format_table,
    guarded_specs,
)
from cospace.server.harness.guard_faults import (
    BURST_S,
    CUT_S,
    GuardFault,
    GuardFaultRun,
    emulated_config,
)
from cospace.server.harness.lockstep_run import RunResult, run_programs
from cospace.server.harness.verify import ScenarioGenerator, _bound
from cospace.sim_backend.lockstep import LockstepSim
from cospace.sim_backend.realtime import InterruptibleController, RealtimeSim

ENTERING_SEED = 9
HOLDING_SEED = 25


@pytest.fixture(scope="module")
def paper() -> CellConfig:
    return load_cell(PAPER_CELL)


@pytest.fixture(scope="module")
def paper_cell(paper: CellConfig) -> CellModel:
    return CellModel(paper)


def _run(
    config: CellConfig, cell: CellModel, fault: GuardFault, seed: int
) -> tuple[RunResult, GuardFaultRun, list[tuple[float, str, frozenset[str]]]]:
    """Scenario ``seed`` under ``fault``; also every change of each controller's hold reasons
    (time, arm, reasons)."""
    programs, q_start, starts = ScenarioGenerator(cell).scenario(seed, (3, 6))
    method = Guarded()
    hook = GuardFaultRun(fault, method)
    reasons: list[tuple[float, str, frozenset[str]]] = []
    last: dict[str, frozenset[str]] = {}

    def on_step(now: float, sim: LockstepSim, planner: Planner) -> bool:
        assert isinstance(sim, RealtimeSim)
        for name, ctrl in sim.arm_controllers.items():
            if ctrl.hold_reasons != last.get(name, frozenset()):
                last[name] = ctrl.hold_reasons
                reasons.append((now, name, ctrl.hold_reasons))
        return hook(now, sim, planner)

    res = run_programs(
        emulated_config(config, fault),
        cell,
        method,
        programs,
        q_start,
        start_times=starts,
        t_max=_bound(config, programs),
        on_action=hook.saw,
        on_step=on_step,
        link=hook,
    )
    return res, hook, reasons


def _safe(res: RunResult) -> None:
    assert res.collisions == 0
    assert res.invariant_violations == 0, res.first_violation
    assert res.max_overrun_m <= 1e-6


def test_the_guarded_rows_come_with_the_guarded_method_only(paper: CellConfig) -> None:
    plain = default_specs(paper)
    assert not any(s.guard for s in plain)
    guarded = default_specs(paper, "guarded")
    assert guarded[: len(plain)] == plain
    assert [s.name for s in guarded[len(plain) :]] == [s.name for s in guarded_specs()]
    with pytest.raises(ValueError, match="kind"):
        GuardFault("sabotage")
    judged = {s.name: s.judged for s in guarded_specs()}
    assert not judged["guard: hold at 2× the latency"] and not judged["guard: hold ignored"]
    assert judged["guard: hold at the declared latency"]


def test_a_link_cut_while_entering_is_held_by_the_controllers_own_expiry(
    paper: CellConfig, paper_cell: CellModel
) -> None:
    res, hook, reasons = _run(paper, paper_cell, GuardFault("cut"), ENTERING_SEED)
    assert hook.onset is not None and hook.entering == "arm1"
    t0, t1 = hook.window
    assert t1 - t0 == pytest.approx(CUT_S)
    # no renewal reaches it: its authority expires and latches a hold within the cut
    latched = [t for t, arm, why in reasons if arm == "arm1" and "expired" in why]
    assert latched and t0 < latched[0] < t1
    assert hook.samples and hook.samples[0] < CUT_S  # at rest before the link is back
    _safe(res)
    assert res.completed and not res.failed  # the planner resumes it once the link is back


@pytest.mark.parametrize("kind", ["stall-", "stall+"])
def test_a_planner_stalled_to_just_before_or_after_expiry(
    paper: CellConfig, paper_cell: CellModel, kind: str
) -> None:
    """Woken just before the authority expires, the planner renews it in time; just after, the
    controller has latched a hold on expiry, which the late renewal's resume lifts."""
    res, hook, reasons = _run(paper, paper_cell, GuardFault(kind), ENTERING_SEED)
    assert hook.onset is not None
    t0, t1 = hook.window
    latched = [t for t, arm, why in reasons if arm == hook.entering and "expired" in why]
    if kind == "stall-":
        assert not latched
    else:
        assert latched and t0 < latched[0] <= t1
    _safe(res)
    assert res.completed and not res.failed


def test_lost_reports_while_entering(paper: CellConfig, paper_cell: CellModel) -> None:
    res, hook, _ = _run(paper, paper_cell, GuardFault("burst"), ENTERING_SEED)
    assert hook.onset is not None
    assert hook.window[1] - hook.window[0] == pytest.approx(BURST_S)
    _safe(res)
    assert res.completed and not res.failed


def test_a_leaving_arm_that_stops_dead(paper: CellConfig, paper_cell: CellModel) -> None:
    """The entering arm goes on to where its authority ends and is held there; after
    ``deadlock_fail_s`` its motion is stopped and its command fails; the halted arm's motion
    never ends, so the run ends on purpose."""
    res, hook, reasons = _run(paper, paper_cell, GuardFault("dead"), ENTERING_SEED)
    assert hook.onset is not None and hook.end_at is not None
    assert any(arm == "arm2" and "halted" in why for _, arm, why in reasons)
    assert hook.samples  # the entering arm came to rest, held
    assert any(f.startswith(f"{hook.entering}:") and "stopped" in f for f in res.failed)
    assert not res.completed
    _safe(res)


def test_an_unauthorised_resume_is_stopped(paper: CellConfig, paper_cell: CellModel) -> None:
    res, hook, _ = _run(paper, paper_cell, GuardFault("resume"), HOLDING_SEED)
    assert hook.onset is not None and hook.moved_at is not None
    stops = [t for arm, t in hook.stops if arm == hook.entering]
    assert stops, "the planner did not stop the arm that moved while held"
    # detected from its next changed reports: within the feedback delay and a few periods
    assert 0.0 < stops[0] - hook.moved_at < 0.2
    assert hook.samples and hook.samples[0] < 1.5  # then at rest: stop time 1 s
    assert any(f.startswith(f"{hook.entering}:") and "stopped" in f for f in res.failed)
    _safe(res)


def test_a_hold_is_timed_to_rest_and_a_slower_controller_is_flagged(
    paper: CellConfig, paper_cell: CellModel
) -> None:
    res, hook, _ = _run(paper, paper_cell, GuardFault("hold"), HOLDING_SEED)
    assert hook.samples and 0.1 < hook.samples[0] < 1.5  # latency 0.1 s + stop time 1 s
    _safe(res)
    slow, _, _ = _run(paper, paper_cell, GuardFault("hold", latency_factor=5.0), HOLDING_SEED)
    assert slow.invariant_violations > 0
    assert "true stop region leaves its reservation" in slow.first_violation


def test_the_matrix_reports_the_guarded_rows(paper: CellConfig, paper_cell: CellModel) -> None:
    specs = [s for s in guarded_specs() if s.guard is not None and s.guard.kind != "hold"]
    specs.append(FaultSpec("5× latency", guard=GuardFault("hold", latency_factor=5.0)))
    rows = fault_matrix(paper, 1, HOLDING_SEED, method="guarded", specs=specs, cell=paper_cell)
    assert all(r.guard and r.runs == 1 for r in rows)
    assert all_kept(rows)  # the 5× row is not judged
    by = {r.fault: r for r in rows}
    assert by["5× latency"].invariant_violations > 0 and not by["5× latency"].judged
    assert not all_kept([by["5× latency"].__class__(**{**vars(by["5× latency"]), "judged": True})])
    table = format_table(rows)
    assert "(measured, not judged)" in table and "(1 triggered)" in table
    with pytest.raises(ValueError, match="needs method guarded"):
        fault_matrix(paper, 1, 1, specs=specs[:1], cell=paper_cell)


def test_an_ignored_hold_escalates_to_stop_within_the_latency_and_a_few_periods(
    paper: CellConfig, paper_cell: CellModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The controller ignores ``pause`` and its movement authority (so nothing but the
    planner's reports can tell): the reports show the arm not braking by the declared hold
    latency plus at most three feedback periods (two when it was cruising into it), and the
    planner stops it — long before it should have been at rest (latency + 1 s), and inside its
    reservation."""
    monkeypatch.setattr(InterruptibleController, "authorize", lambda self, *a: None)
    res, hook, _ = _run(paper, paper_cell, GuardFault("ignore"), HOLDING_SEED)
    assert hook.onset is not None
    stops = [t for arm, t in hook.stops if arm == hook.entering]
    assert stops, "the ignored hold was not escalated"
    t = paper.timing
    stop = paper.arms[0].stop
    assert stop is not None
    budget = stop.hold_latency_s + 3 * t.feedback_period_s + t.feedback_delay_s + 2 * 0.01
    assert 0.0 < stops[0] - hook.onset <= budget + 1e-9, stops[0] - hook.onset
    assert res.strays >= 1
    assert hook.samples and hook.samples[0] < stop.hold_latency_s + 1.0 + budget
    _safe(res)


def test_an_ignored_hold_under_a_braking_authority_is_caught_when_the_arm_goes_on(
    paper: CellConfig, paper_cell: CellModel
) -> None:
    """The controller ignores ``pause`` but brakes for its own movement authority: the reports
    look like braking, so nothing is concluded until the authority is extended and the arm,
    still unheld at its controller, speeds up: then it is stopped."""
    res, hook, _ = _run(paper, paper_cell, GuardFault("ignore"), HOLDING_SEED)
    assert res.strays >= 1 and any(arm == hook.entering for arm, _ in hook.stops)
    _safe(res)


def test_honest_holds_are_never_taken_for_strays(paper: CellConfig, paper_cell: CellModel) -> None:
    """Holds honoured at the declared latency (both seeds' holds): no arm is stopped for
    straying."""
    for seed in (ENTERING_SEED, HOLDING_SEED):
        res, _, _ = _run(paper, paper_cell, GuardFault("hold"), seed)
        assert res.holds >= 1 or seed == ENTERING_SEED
        assert res.strays == 0, res.failed
        _safe(res)
