"""Method ``guarded`` in the lockstep simulator with MuJoCo ground truth (Table 3 twice).

The checks that make the basis falsifiable: with the declared stop data equal to the
emulator's true data the run is collision- and violation-free and faster than whole-path
reservation; with a controller that stops later than its cell declares, or one that ignores
both the authority and the hold, the ground truth reports violations.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from typing import Any

import pytest

from cospace.clients.scenarios.table3 import table3_program
from cospace.deploy import PAPER_CELL
from cospace.protocol.planner_events import Fault
from cospace.robots.cell import CellConfig, load_cell, parse_cell
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import Guarded, make_method
from cospace.server.core.planner import Planner
from cospace.server.harness.apps import AppCase, load_case
from cospace.server.harness.lockstep_run import RunResult, run_programs
from cospace.server.harness.scenario_setup import moves, start_configuration
from cospace.sim_backend.lockstep import LockstepSim
from cospace.sim_backend.realtime import InterruptibleController, RealtimeSim


def _run(config: CellConfig, method: str = "guarded") -> RunResult:
    cell = CellModel(config)
    arms = [a.name for a in config.arms[:2]]
    programs = {a: moves(a, table3_program(a)) for a in arms}
    q_start = {a: start_configuration(cell, a, table3_program(a)[0][1]) for a in arms}
    return run_programs(config, cell, make_method(method), programs, q_start, t_max=120.0)


def _run_case(
    config: CellConfig,
    method: Guarded,
    case: AppCase,
    *,
    cell: CellModel | None = None,
    on_step: Callable[[float, LockstepSim, Planner], bool] | None = None,
) -> RunResult:
    """``case`` (a ``bench apps`` scenario) in the lockstep simulator under ``method``."""
    return run_programs(
        config,
        cell or CellModel(config),
        method,
        case.programs,
        case.q_start,
        start_times=case.start_times,
        t_max=case.t_max,
        on_step=on_step,
    )


@pytest.fixture(scope="module")
def paper() -> CellConfig:
    return load_cell(PAPER_CELL)


@pytest.fixture(scope="module")
def guarded_run(paper: CellConfig) -> RunResult:
    return _run(paper)


def test_guarded_is_safe_and_beats_whole_path_reservation(
    paper: CellConfig, guarded_run: RunResult
) -> None:
    r = guarded_run
    assert r.completed and not r.failed
    assert r.collisions == 0
    assert r.invariant_violations == 0, r.first_violation
    assert r.max_overrun_m <= 1e-6
    assert r.guarded_releases >= 1
    timed = _run(paper, "timed")
    assert r.makespan < timed.makespan - 2.0  # measured: 32.4 s against 36.4 s


def _variant(**emulated: Any) -> CellConfig:
    data = tomllib.loads(PAPER_CELL.read_text(encoding="utf-8"))
    for arm in data["arms"]:
        arm["emulated_stop"] = {**arm["stop"], **emulated}
    return parse_cell(data, "paper-variant")


def _handover(config: CellConfig) -> RunResult:
    """The handover scenario (Ex. 7), where the guard has to hold the entering arm."""
    case = load_case("handover")
    return _run_case(config, Guarded(), case)


def test_the_guard_holds_and_resumes_where_the_leaving_arm_is_slow(paper: CellConfig) -> None:
    r = _handover(paper)
    assert r.holds >= 1 and r.resumes == r.holds
    assert r.collisions == 0 and r.invariant_violations == 0, r.first_violation
    assert r.completed and not r.failed


def test_a_controller_slower_to_hold_than_declared_is_caught() -> None:
    """True hold latency 0.5 s against the declared 0.1 s: where a hold issued now would
    leave the arm is outside its reservation (the controller's own authority check, which
    needs no link, still keeps it short of the limit)."""
    r = _handover(_variant(hold_latency_s=0.5))
    assert r.invariant_violations > 0
    assert "true stop region leaves its reservation" in r.first_violation
    assert r.collisions == 0


def _stop_leaving_arm_dead(config: CellConfig) -> RunResult:
    """Handover with the leaving arm stopped dead (braking to rest, never going on) as soon as
    another arm first enters its space under a partial authority."""
    case = load_case("handover")
    cell = CellModel(config)
    method = Guarded()
    stopped: list[str] = []

    def on_step(now: float, sim: LockstepSim, planner: Planner) -> bool:
        if stopped:
            return now > 40.0
        for rec in planner.arms:
            if method.holds(rec, now):
                for other in planner.arms:
                    if other.index != rec.index and other.state == "BUSY":
                        assert isinstance(sim, RealtimeSim)
                        sim.arm_controllers[other.name]._add("pause")  # dead: no resume
                        stopped.append(other.name)
        return False

    return _run_case(config, method, case, cell=cell, on_step=on_step)


def test_a_leaving_arm_that_stops_dead_holds_the_entering_one(paper: CellConfig) -> None:
    """Held, then (after deadlock_fail_s, 10 s) stopped: its command fails, nothing collides."""
    r = _stop_leaving_arm_dead(paper)
    assert r.collisions == 0
    assert r.invariant_violations == 0, r.first_violation
    assert r.max_overrun_m <= 1e-6
    assert r.holds >= 1
    assert any("stopped" in f for f in r.failed), r.failed


@pytest.mark.parametrize("ignored", ["authorize", "pause"])
def test_either_channel_alone_keeps_the_entering_arm_short(
    paper: CellConfig, monkeypatch: pytest.MonkeyPatch, ignored: str
) -> None:
    """The controller ignores its movement authority (the planner's hold must do) or the
    planner's hold (its own authority check must do), and the leaving arm stops dead."""
    monkeypatch.setattr(InterruptibleController, ignored, lambda self, *a: None)
    r = _stop_leaving_arm_dead(paper)
    assert r.collisions == 0
    assert r.invariant_violations == 0, r.first_violation


def test_a_controller_ignoring_authority_and_hold_is_stopped_in_time(
    paper: CellConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A double fault (authority and hold both ignored): the reports show the arm not braking
    within a few feedback periods of the hold, and the escalated ``stop`` keeps it inside its
    reservation."""
    monkeypatch.setattr(InterruptibleController, "authorize", lambda self, *a: None)
    monkeypatch.setattr(InterruptibleController, "pause", lambda self: None)
    r = _stop_leaving_arm_dead(paper)
    assert r.collisions == 0
    assert r.invariant_violations == 0, r.first_violation
    assert r.strays >= 1 and r.failed


def test_a_controller_ignoring_authority_hold_and_stop_is_caught(
    paper: CellConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A triple fault: nothing the planner sends stops the entering arm, and the ground truth
    says so."""
    monkeypatch.setattr(InterruptibleController, "authorize", lambda self, *a: None)
    monkeypatch.setattr(InterruptibleController, "pause", lambda self: None)
    monkeypatch.setattr(InterruptibleController, "stop", lambda self: [])
    r = _stop_leaving_arm_dead(paper)
    assert r.invariant_violations > 0  # and a collision: nothing stopped the entering arm
    assert "reservation" in r.first_violation, r.first_violation


def test_guarded_needs_declared_stop_data() -> None:
    data = tomllib.loads(PAPER_CELL.read_text(encoding="utf-8"))
    del data["arms"][1]["stop"]
    config = parse_cell(data, "no-stop")
    with pytest.raises(ValueError, match=r"arms\.1\.stop \(arm2\)"):
        Planner(CellModel(config), Guarded())


def _renewal_after(
    paper: CellConfig, delay_s: float, *, app_paused: bool = False
) -> tuple[list[str], Guarded]:
    """Handover until the first partial authority, then one planner tick ``delay_s`` after its
    expiry (negative: before it), with the arm paused by its application if ``app_paused``: the
    kinds of the actions that tick returns."""
    case = load_case("handover")
    method = Guarded()
    kinds: list[str] = []

    def on_step(now: float, sim: LockstepSim, planner: Planner) -> bool:
        partial = [a for a in method._auth.values() if not a.complete and not a.held]
        if not partial:
            return False
        if app_paused:
            arm = next(i for i, a in method._auth.items() if a is partial[0])
            planner.arms[arm].paused = True
        kinds.extend(type(a).__name__ for a in planner.tick(partial[0].expires + delay_s))
        return True

    _run_case(paper, method, case, on_step=on_step)
    assert kinds, "no guarded release in handover"
    return kinds, method


def test_a_late_renewal_lifts_the_expiry_latch_it_may_have_caused(paper: CellConfig) -> None:
    """A renewal sent after the controller's authority may have expired (a stalled daemon) is
    followed by a resume, which lifts the latched expiry hold (the guard may hold the arm again
    right after, on its own account); a renewal in time is not."""
    kinds, method = _renewal_after(paper, 0.2)
    assert "Authorize" in kinds and "Resume" in kinds
    assert kinds.index("Authorize") < kinds.index("Resume")  # the new authority first
    assert method.guard_stats.late_renewals == 1
    kinds, method = _renewal_after(paper, -0.45)  # at half-life, as a healthy daemon renews
    assert "Authorize" in kinds and "Resume" not in kinds
    assert method.guard_stats.late_renewals == 0
    # an application's own pause is never lifted by it
    kinds, method = _renewal_after(paper, 0.2, app_paused=True)
    assert "Authorize" in kinds and "Resume" not in kinds


def test_an_arm_latched_by_a_renewal_that_came_too_late_is_resumed(
    paper: CellConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Handover with the controller deaf to the renewals of the first guarded motion for 1.5 s
    (a loaded link: they reach it after the authority expired, though the planner sent each in
    time): the controller latches an expiry hold the planner cannot see from its clock.  The arm
    then reports no motion since the last authority, so the next renewal is followed by a
    resume, and every command ends; without that resume the arm stands latched to the end."""
    case = load_case("handover")
    method = Guarded()
    original = InterruptibleController.authorize
    first: dict[str, float] = {}
    dropped: list[float] = []

    def deaf(self: InterruptibleController, cmd_id: str, limit: float, expires: float) -> None:
        if not first:
            first[cmd_id] = self.t  # the first guarded motion's first authority
        start = first.get(cmd_id)
        if start is not None and 0.0 < self.t - start <= 1.5:
            dropped.append(self.t)
            return
        original(self, cmd_id, limit, expires)

    monkeypatch.setattr(InterruptibleController, "authorize", deaf)
    r = _run_case(paper, method, case)
    assert dropped, "no renewal was withheld"
    assert r.completed and not r.failed, (r.completed, r.failed)
    assert method.guard_stats.late_renewals >= 1
    assert r.collisions == 0 and r.invariant_violations == 0, r.first_violation


def test_an_arm_whose_controller_refuses_authorities_is_released_whole_path_only(
    paper: CellConfig,
) -> None:
    """Handover under ``guarded`` with both controllers saying they enforce no authorities (a
    Yaskawa or UR adapter): no guarded release, no authority sent, and nothing collides."""
    case = load_case("handover")
    method = Guarded()
    authorizations: list[object] = []

    def on_step(now: float, sim: LockstepSim, planner: Planner) -> bool:
        for rec in planner.arms:
            rec.authorities = False
        return False

    original = Guarded._authorize

    def spy(self: Guarded, *args: Any) -> None:
        authorizations.append(args)
        original(self, *args)

    Guarded._authorize = spy  # type: ignore[method-assign]
    try:
        r = _run_case(paper, method, case, on_step=on_step)
    finally:
        Guarded._authorize = original  # type: ignore[method-assign]
    assert r.completed and not r.failed
    assert r.collisions == 0 and r.invariant_violations == 0
    assert r.guarded_releases == 0 and authorizations == []


def test_the_guard_measures_from_the_reported_position_on_the_path(paper: CellConfig) -> None:
    """Handover: the guard's position along a guarded motion is the last report projected on
    the tool line — ahead of where the arm really is now by no more than full speed over the
    report's age (the premise of its envelope), and short of the end of the report's segment
    (the coarser bound it had before) on most ticks."""
    case = load_case("handover")
    method = Guarded()
    ahead: list[float] = []
    behind_end = 0

    def on_step(now: float, sim: LockstepSim, planner: Planner) -> bool:
        nonlocal behind_end
        for arm, auth in method._auth.items():
            rec = planner.arms[arm]
            if auth.complete or rec.t_feedback is None or auth.sweep.model != "linear":
                continue
            sw = auth.sweep
            length = sw.length
            reached = method._reached(rec, auth, length)
            d = (sw.tool_xyz[-1] - sw.tool_xyz[0]) / length
            true_now = float((sim.tool_pose(rec.name)[:3, 3] - sw.tool_xyz[0]) @ d)
            v = paper.timing.max_speed_mm_s * 1e-3
            ahead.append(true_now - reached - v * (now - rec.t_feedback))
            seg_end = float(sw.s[min(rec.progress + 1, sw.segments)]) * length
            behind_end += int(reached < seg_end - 1e-3)
        return False

    r = _run_case(paper, method, case, on_step=on_step)
    assert r.collisions == 0 and r.invariant_violations == 0, r.first_violation
    assert ahead, "no guarded motion in handover"
    assert max(ahead) <= 1e-6  # never ahead of the bound the envelope assumes
    assert behind_end > len(ahead) // 2


def _handover_with(
    config: CellConfig, inject: Any = None
) -> tuple[RunResult, Guarded, list[float]]:
    """Handover under ``guarded``; ``inject(now, sim, planner, method)`` runs every step.
    Returns the run, the method and the times of the guard's holds."""
    case = load_case("handover")
    method = Guarded()
    holds: list[float] = []

    def on_step(now: float, sim: LockstepSim, planner: Planner) -> bool:
        for auth in method._auth.values():
            if auth.held and (not holds or holds[-1] != auth.hold_since):
                holds.append(auth.hold_since)
        if inject is not None:
            inject(now, sim, planner, method)
        return False

    r = _run_case(config, method, case, on_step=on_step)
    return r, method, holds


def test_a_hold_honoured_within_the_declared_profile_is_no_stray(paper: CellConfig) -> None:
    r, method, holds = _handover_with(paper)
    assert holds and method.guard_stats.strays == 0
    assert r.completed and not r.failed


def _leaving_arm_dead(now: float, sim: LockstepSim, planner: Planner, method: Guarded) -> None:
    """The first time the guard holds an arm, the arm it waits for stops dead (a pause that is
    never resumed): the hold lasts until ``deadlock_fail_s``."""
    assert isinstance(sim, RealtimeSim)
    if getattr(sim, "_dead", False):
        return
    for rec in planner.arms:
        auth = method._auth.get(rec.index)
        if auth is not None and auth.held:
            for other in planner.arms:
                if other.index != rec.index and other.state == "BUSY":
                    sim.arm_controllers[other.name]._add("pause")
                    sim._dead = True  # type: ignore[attr-defined]


def test_a_late_hold_past_the_declared_profile_is_escalated_to_a_stop(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A double fault: the controller holds after 0.5 s against the declared 0.1 s and ignores
    its authority (the leaving arm stopped dead): the arm's reports pass where the declared
    profile had it stop, and the guard stops it at once; its command fails.  (With the
    authority honoured the controller's own check brakes the arm short of the limit, inside the
    envelope the guard assumed, and a late hold is not seen from feedback: the ground truth's
    true-stop-region check is what flags it, test above.)"""
    monkeypatch.setattr(InterruptibleController, "authorize", lambda self, *a: None)
    r, method, holds = _handover_with(_variant(hold_latency_s=0.5), _leaving_arm_dead)
    assert holds and method.guard_stats.strays >= 1
    assert any("stopped" in f for f in r.failed), r.failed


def test_motion_while_held_is_stopped(paper: CellConfig) -> None:
    """An unauthorised resume (a pendant, an external start) of an arm the guard holds and that
    has come to rest: the next changed report stops it (its authority, still enforced by the
    controller, keeps it short of the limit meanwhile)."""
    resumed: list[str] = []

    def inject(now: float, sim: LockstepSim, planner: Planner, method: Guarded) -> None:
        _leaving_arm_dead(now, sim, planner, method)
        if resumed:
            return
        assert isinstance(sim, RealtimeSim)
        for arm, auth in method._auth.items():
            ctl = sim.arm_controllers[planner.arms[arm].name]
            # at rest on the planner's hold alone: the hold is lifted behind the planner's back
            if auth.held and now > auth.hold_since + 1.5 and ctl._reasons == {"pause"}:
                ctl._drop("pause")
                resumed.append(ctl.name)

    r, method, _ = _handover_with(paper, inject)
    assert resumed, "no arm rested on the planner's hold alone"
    assert method.guard_stats.strays >= 1
    assert any("stopped" in f for f in r.failed), r.failed
    assert r.collisions == 0 and r.invariant_violations == 0, r.first_violation


def test_a_done_short_of_the_authority_is_left_reservation(paper: CellConfig) -> None:
    """Handover until the first motion under a partial authority, then its controller reports
    it done (a controller that ran to the end regardless, or lies): ``left_reservation``,
    every release held."""
    case = load_case("handover")
    method = Guarded()
    faults: list[tuple[str, str]] = []

    def on_step(now: float, sim: LockstepSim, planner: Planner) -> bool:
        partial = [(a, x) for a, x in method._auth.items() if not x.complete]
        if not partial:
            return False
        arm, auth = partial[0]
        name = planner.arms[arm].name
        for act in planner.motion_done(name, auth.cmd_id, now):
            event = getattr(act, "event", None)
            if isinstance(event, Fault):
                faults.append((event.code, event.reason))
        assert planner.arms[arm].fault is not None
        assert planner.holds_of(planner.arms[1 - arm], now) >= {"fault"}
        return True

    _run_case(paper, method, case, on_step=on_step)
    assert faults and faults[0][0] == "left_reservation"
    assert "done" in faults[0][1]


def test_a_late_guard_run_widens_the_envelope_for_a_while(paper: CellConfig) -> None:
    """The envelope counts on the guard running again within a tick period.  When it ran
    later (a stalled daemon loop), the gap seen is counted instead for ``GAP_WINDOW_S``, so a
    hold is decided as early as the measured cadence needs; then the tick period again."""
    from cospace.server.core.methods.guarded import GAP_WINDOW_S

    cell = CellModel(paper)
    method = Guarded()
    Planner(cell, method)
    q = start_configuration(cell, "arm1", table3_program("arm1")[0][1])
    sweep = cell.sweep(0, q, q_target=q + 0.05)
    v = method._speed_bound(0, sweep)
    out: list[Any] = []
    t = 0.0
    for _ in range(3):
        method._guard(t, out)
        t += paper.network.tick_period_s
    t -= paper.network.tick_period_s
    nominal = method._envelope(0, sweep, 0.0, t)
    t += 0.06  # 60 ms until the next run instead of 10
    method._guard(t, out)
    assert method._envelope(0, sweep, 0.0, t) == pytest.approx(nominal + v * 0.05)
    assert method.guard_stats.late_evaluations == 1
    assert method.guard_stats.longest_gap_s == pytest.approx(0.06)
    end = t + GAP_WINDOW_S + 0.05
    while t < end:
        t += paper.network.tick_period_s
        method._guard(t, out)
    assert method._envelope(0, sweep, 0.0, t) == pytest.approx(nominal)
    assert method.guard_stats.late_evaluations == 1 and not out
