"""The feedback fault matrix (``cospace verify faults``).

The random scenarios of :class:`cospace.server.harness.verify.ScenarioGenerator` are run in the
lockstep simulator under each fault of the feedback link
(:class:`cospace.sim_backend.lockstep.FeedbackFaults` plus the link delay): delays of 0 / 50 / 200
/ 1000 ms with jitter, 10 % and 50 % of the reports dropped, one arm's reports frozen for 2 s,
reordered reports (jitter larger than the feedback period) and 30 % duplicated reports; and under
two faults of a controller that does not follow the modelled path
(:class:`cospace.sim_backend.controller.PathDeviation`): joint interpolation where a straight tool
line is modelled, and a constant 30 mm error on every tool-pose target (towards the cell centre).
Every planner action is observed, and per fault we count:

- commands accepted, done and failed (with reasons); *lost* = accepted but neither done nor
  failed at the end of the run (the promise: 0);
- ground-truth collisions (MuJoCo) and invariant violations (an arm's true occupancy outside its
  reservation, i.e. an element freed on a guess) (the promise: 0);
- held: accepted commands neither done nor failed at the end while a planner Fault is still
  active (held on purpose, e.g. behind a latched ``left_reservation``); lost: the same with no
  Fault active, i.e. silently dropped;
- stalls: runs that did not finish within a generous bound (fail closed may be slow);
- hold time, measured against the simulator's ground truth: for the freeze fault, from the
  first instant the frozen arm really moves while its reports stand still (the *onset*: a
  freeze of a standing arm is harmless and undetectable) to its first Fault and to its
  ``stale_feedback`` Fault; for the off-path faults, from the first instant the arm's true
  occupancy leaves its reservation to its ``left_reservation`` Fault (which holds every
  arm's releases); worst and median over runs; for every fault, the longest period an arm was
  held as stale.

An off-path run ends early once the fault is raised and every controller is idle (the fault is
latched: nothing more would be released).  The arm that freezes or strays is arm ``i mod n``
in run ``i``.

Run ``i`` of fault ``f`` uses scenario seed ``seed + i`` and link seed ``seed + i`` for every
fault, so the rows differ only in the fault.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cospace.protocol.planner_events import Accepted, Done, Failed, Fault, Rejected
from cospace.robots.cell import CellConfig
from cospace.server.core.actions import Action, Notify
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import make_method
from cospace.server.core.methods.guarded import Guarded
from cospace.server.core.planner import Planner
from cospace.server.harness.guard_faults import (
    BURST_S,
    CUT_S,
    STALL_EPS_S,
    GuardFault,
    GuardFaultRun,
    emulated_config,
)
from cospace.server.harness.lockstep_run import run_programs
from cospace.server.harness.verify import ScenarioGenerator, _bound
from cospace.sim_backend.controller import PathDeviation
from cospace.sim_backend.lockstep import FeedbackFaults, LockstepSim

FREEZE_S = 2.0
"""How long the freeze fault holds one arm's reported configuration (s)."""
FREEZE_FROM_S = 2.5
"""When the freeze starts (s): after every arm has started (start times are drawn in [0, 2])."""
DELAYS_MS = (0, 50, 200, 1000)
POSE_ERROR_M = 0.03
"""The constant pose error of the off-path fault (m), towards the cell centre."""
MOVED_EPS_RAD = 1e-7
"""A true joint change (rad) beyond which a frozen arm counts as moving (the freeze onset)."""


@dataclass(frozen=True)
class FaultSpec:
    """One fault of the matrix: a link delay (s) and the link faults (seed set per run)."""

    name: str
    delay_s: float = 0.0
    jitter_s: float = 0.0
    drop_fraction: float = 0.0
    duplicate_fraction: float = 0.0
    freeze: bool = False
    off_path: str = ""
    """``"joint"`` (joint interpolation of tool-pose moves) or ``"offset"`` (pose error)."""
    guard: GuardFault | None = None
    """A fault of the guarded basis (:mod:`cospace.server.harness.guard_faults`)."""

    @property
    def judged(self) -> bool:
        """False for a row measured and reported but not held to the promises."""
        return self.guard is None or self.guard.judged


def default_specs(config: CellConfig, method: str = "allocation") -> list[FaultSpec]:
    """The matrix of the issue: delays with jitter, drops, freeze, reorder, duplicates, a
    controller off its path; with ``method`` ``guarded`` also the guarded basis' faults
    (:func:`guarded_specs`)."""
    period = config.timing.feedback_period_s
    specs = [
        FaultSpec(f"delay {ms} ms", delay_s=ms / 1000.0, jitter_s=max(0.2 * ms / 1000.0, 0.01))
        for ms in DELAYS_MS
    ]
    specs += [
        FaultSpec("drop 10 %", drop_fraction=0.1),
        FaultSpec("drop 50 %", drop_fraction=0.5),
        FaultSpec(f"freeze {FREEZE_S:g} s", freeze=True),
        FaultSpec("reorder", jitter_s=3.0 * period),
        FaultSpec("duplicate 30 %", jitter_s=period, duplicate_fraction=0.3),
        FaultSpec("off-path: joint interpolation", off_path="joint"),
        FaultSpec(f"off-path: {POSE_ERROR_M * 1000:g} mm pose error", off_path="offset"),
    ]
    if method == "guarded":
        specs += guarded_specs()
    return specs


def guarded_specs() -> list[FaultSpec]:
    """The guarded basis' rows (:mod:`cospace.server.harness.guard_faults`)."""
    ms = f"{STALL_EPS_S * 1000:g} ms"
    return [
        FaultSpec("guard: hold at the declared latency", guard=GuardFault("hold")),
        FaultSpec("guard: hold at 2× the latency", guard=GuardFault("hold", latency_factor=2.0)),
        FaultSpec("guard: hold ignored", guard=GuardFault("ignore")),
        FaultSpec(f"guard: link cut {CUT_S:g} s while entering", guard=GuardFault("cut")),
        FaultSpec(f"guard: planner stalled to expiry − {ms}", guard=GuardFault("stall-")),
        FaultSpec(f"guard: planner stalled to expiry + {ms}", guard=GuardFault("stall+")),
        FaultSpec(f"guard: reports lost {BURST_S:g} s while entering", guard=GuardFault("burst")),
        FaultSpec("guard: leaving arm stops dead", guard=GuardFault("dead")),
        FaultSpec("guard: unauthorised resume", guard=GuardFault("resume")),
    ]


def deviation_for(spec: FaultSpec, cell: CellModel, arm: int) -> PathDeviation | None:
    """The controller fault of ``spec`` for arm index ``arm`` (None for link faults)."""
    if spec.off_path == "joint":
        return PathDeviation(joint_interpolation=True)
    if spec.off_path == "offset":
        centre = np.mean([a.kin.X_WB[:3, 3] for a in cell.arms], axis=0)
        d = centre - cell.arms[arm].kin.X_WB[:3, 3]
        d[2] = 0.0
        n = float(np.linalg.norm(d))
        u = d / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
        off = POSE_ERROR_M * u
        return PathDeviation(tool_offset_m=(float(off[0]), float(off[1]), float(off[2])))
    if spec.off_path:
        raise ValueError(f"unknown off_path fault {spec.off_path!r}")
    return None


@dataclass
class FaultRow:
    """What one fault did over its runs."""

    fault: str
    runs: int = 0
    accepted: int = 0
    done: int = 0
    failed: int = 0
    rejected: int = 0
    held: int = 0
    """Accepted commands neither done nor failed at the end, held by a fault still active."""
    lost: int = 0
    """Accepted commands neither done nor failed at the end with no fault holding them."""
    collisions: int = 0
    invariant_violations: int = 0
    stalls: int = 0
    stale_faults: int = 0
    hold_s: float | None = None
    """Freeze: max over runs of the time from the freeze onset to the stale_feedback Fault."""
    first_hold_s: float | None = None
    """Freeze: max over runs of the time from the freeze onset to the first Fault (any code) of
    the frozen arm; off-path: from the arm leaving its reservation to left_reservation."""
    hold_samples: list[float] = field(default_factory=list)
    """The per-run times behind :attr:`first_hold_s` (s; negative: the fault came first)."""
    departures: int = 0
    """Off-path: runs in which the arm's true occupancy left its reservation."""
    undetected: int = 0
    """Off-path: runs in which it left and no left_reservation Fault followed (should be 0)."""
    hold_codes: list[str] = field(default_factory=list)
    latched: list[str] = field(default_factory=list)
    """Faults still active at the end of a run (``arm:code``)."""
    longest_stale_s: float = 0.0
    """Longest period an arm was held as stale (s)."""
    unheld_freezes: int = 0
    """Freeze runs in which no stale_feedback Fault followed the freeze (should be 0)."""
    failure_reasons: list[str] = field(default_factory=list)
    first_problem: str = ""
    judged: bool = True
    """False: measured and reported, not held to the promises (:attr:`FaultSpec.judged`)."""
    guard: bool = False
    """A guarded basis row: :attr:`first_hold_s` / :attr:`hold_samples` are from each onset to
    the affected arm standing still (ground truth)."""
    went_on: int = 0
    """Guarded rows: onsets after which the affected arm ended its motion unheld."""
    ended_early: int = 0
    """Guarded rows: runs ended on purpose before every command ended (``leaving arm stops
    dead``: its motion never ends); not counted as stalls."""
    triggered: int = 0
    """Guarded rows: runs in which the fault was injected (the others are checked all the
    same)."""

    def as_json(self) -> dict[str, Any]:
        """The row as a JSON object (times in s)."""
        return {
            "fault": self.fault,
            "runs": self.runs,
            "accepted": self.accepted,
            "done": self.done,
            "failed": self.failed,
            "rejected": self.rejected,
            "held": self.held,
            "lost": self.lost,
            "collisions": self.collisions,
            "invariant_violations": self.invariant_violations,
            "stalls": self.stalls,
            "stale_faults": self.stale_faults,
            "hold_s": _r(self.hold_s),
            "first_hold_s": _r(self.first_hold_s),
            "median_hold_s": _r(self.median_hold_s),
            "hold_samples_s": [round(v, 3) for v in self.hold_samples],
            "departures": self.departures,
            "undetected": self.undetected,
            "hold_codes": sorted(set(self.hold_codes)),
            "latched": sorted(set(self.latched)),
            "longest_stale_s": round(self.longest_stale_s, 3),
            "unheld_freezes": self.unheld_freezes,
            "failure_reasons": sorted(set(self.failure_reasons)),
            "first_problem": self.first_problem,
            "judged": self.judged,
            "guard": self.guard,
            "triggered": self.triggered,
            "went_on": self.went_on,
            "ended_early": self.ended_early,
        }

    @property
    def median_hold_s(self) -> float | None:
        """Median of :attr:`hold_samples` (None without samples)."""
        return statistics.median(self.hold_samples) if self.hold_samples else None


def _r(v: float | None) -> float | None:
    return None if v is None else round(v, 3)


def _max(a: float | None, b: float) -> float:
    return b if a is None else max(a, b)


class _Observer:
    """Collects, from the planner's actions, what the matrix reports."""

    def __init__(self) -> None:
        self.accepted: set[tuple[str, str]] = set()
        self.done: set[tuple[str, str]] = set()
        self.failed: dict[tuple[str, str], str] = {}
        self.rejected: set[tuple[str, str]] = set()
        self.active: dict[tuple[str, str], float] = {}
        self.first_fault: list[tuple[str, str, float]] = []
        self.stale_since: dict[str, float] = {}
        self.stale_raised: list[tuple[str, float]] = []
        self.longest_stale = 0.0

    def __call__(self, act: Action, now: float) -> None:
        if not isinstance(act, Notify):
            return
        ev = act.event
        key = (act.arm, getattr(ev, "cmd_id", ""))
        if isinstance(ev, Accepted):
            self.accepted.add(key)
        elif isinstance(ev, Done):
            self.done.add(key)
        elif isinstance(ev, Failed):
            self.failed[key] = f"{ev.code}: {ev.reason}"
        elif isinstance(ev, Rejected):
            self.rejected.add(key)
        elif isinstance(ev, Fault):
            if ev.active:
                self.active.setdefault((act.arm, ev.code), now)
                self.first_fault.append((act.arm, ev.code, now))
            else:
                self.active.pop((act.arm, ev.code), None)
        if isinstance(ev, Fault) and ev.code == "stale_feedback":
            if ev.active:
                self.stale_since.setdefault(act.arm, now)
                self.stale_raised.append((act.arm, now))
            elif act.arm in self.stale_since:
                self._close(act.arm, now)

    def _close(self, arm: str, now: float) -> None:
        self.longest_stale = max(self.longest_stale, now - self.stale_since.pop(arm))

    def finish(self, now: float) -> None:
        for arm in list(self.stale_since):
            self._close(arm, now)


class _Truth:
    """Ground-truth timing of one run's fault (``run_programs``' ``on_step``).

    ``onset`` (freeze): the first instant the frozen arm really moves while its reports stand
    still; ``left`` (off-path): the first instant its true occupancy is not inside its
    reservation.  Ends an off-path run once the fault is raised and every controller is idle.
    """

    def __init__(self, spec: FaultSpec, arm: str, index: int, obs: _Observer) -> None:
        self.spec = spec
        self.arm = arm
        self.index = index
        self.obs = obs
        self.onset: float | None = None
        self.left: float | None = None

    def __call__(self, now: float, sim: LockstepSim, planner: Planner) -> bool:
        if self.spec.freeze and self.onset is None:
            frozen = sim.frozen_report(self.arm, now)
            if frozen is not None and float(np.max(np.abs(sim.q(self.arm) - frozen))) > (
                MOVED_EPS_RAD
            ):
                self.onset = now
        if not self.spec.off_path:
            return False
        if self.left is None:
            occ = planner.cell.occupancy(self.index, sim.q(self.arm))
            if not planner.table.contains(self.index, occ):
                self.left = now
        return (self.arm, "left_reservation") in self.obs.active and sim.idle()


def fault_matrix(
    config: CellConfig,
    runs_per_fault: int,
    seed: int,
    method: str = "allocation",
    *,
    specs: list[FaultSpec] | None = None,
    commands_per_arm: tuple[int, int] = (3, 6),
    cell: CellModel | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> list[FaultRow]:
    """Run ``runs_per_fault`` random scenarios under each fault of ``specs`` (default: the
    issue's matrix, :func:`default_specs`) with ``method``; one row per fault.  ``progress``,
    if given, is called after each fault's row as ``progress(rows done, rows, fault name)``."""
    cell = cell or CellModel(config)
    gen = ScenarioGenerator(cell)
    arms = [a.name for a in config.arms]
    scenarios = [gen.scenario(seed + i, commands_per_arm) for i in range(runs_per_fault)]
    rows: list[FaultRow] = []
    matrix = specs or default_specs(config, method)
    for spec in matrix:
        row = FaultRow(spec.name, judged=spec.judged, guard=spec.guard is not None)
        for i, (programs, q_start, starts) in enumerate(scenarios):
            arm_i = i % len(arms)
            faulty_arm = arms[arm_i]
            freeze = ((faulty_arm, FREEZE_FROM_S, FREEZE_FROM_S + FREEZE_S),) if spec.freeze else ()
            faults = FeedbackFaults(
                jitter_s=spec.jitter_s,
                drop_fraction=spec.drop_fraction,
                duplicate_fraction=spec.duplicate_fraction,
                freeze=freeze,
                seed=seed + i,
            )
            dev = deviation_for(spec, cell, arm_i)
            obs = _Observer()
            truth = _Truth(spec, faulty_arm, arm_i, obs)
            t_max = _bound(config, programs)
            planning = make_method(method)
            hook: GuardFaultRun | None = None
            ended = False
            on_action: Callable[[Action, float], None] = obs
            on_step: Callable[[float, LockstepSim, Planner], bool] | None = (
                truth if (spec.freeze or spec.off_path) else None
            )
            if spec.guard is not None:
                if not isinstance(planning, Guarded):
                    raise ValueError(f"the fault {spec.name!r} needs method guarded")
                hook = GuardFaultRun(spec.guard, planning)
                on_action = _both(obs, hook.saw)
                on_step = hook
            res = run_programs(
                emulated_config(config, spec.guard) if spec.guard is not None else config,
                cell,
                planning,
                programs,
                q_start,
                start_times=starts,
                t_max=t_max,
                faults=faults,
                feedback_delay_s=spec.delay_s,
                on_action=on_action,
                deviations={faulty_arm: dev} if dev is not None else None,
                on_step=on_step,
                link=hook,
            )
            if hook is not None:
                row.triggered += hook.onset is not None
                row.went_on += hook.went_on
                ended = hook.end_at is not None and not res.completed
                row.ended_early += ended
                row.hold_samples += hook.samples
                if hook.samples:
                    row.first_hold_s = _max(row.first_hold_s, max(hook.samples))
            obs.finish(hook.end_at if hook is not None and ended and hook.end_at else t_max)
            unfinished = obs.accepted - obs.done - set(obs.failed) - obs.rejected
            lost = set() if obs.active else unfinished
            row.runs += 1
            row.accepted += len(obs.accepted)
            row.done += len(obs.done & obs.accepted)
            row.failed += len(set(obs.failed) & obs.accepted)
            row.rejected += len(obs.rejected)
            row.held += len(unfinished) - len(lost)
            row.lost += len(lost)
            row.latched += [f"{a}:{c}" for a, c in obs.active]
            row.collisions += res.collisions
            row.invariant_violations += res.invariant_violations
            row.stalls += not res.completed and not ended
            row.stale_faults += len(obs.stale_raised)
            row.longest_stale_s = max(row.longest_stale_s, obs.longest_stale)
            row.failure_reasons += list(obs.failed.values())
            if spec.freeze and truth.onset is not None:
                onset = truth.onset
                stale = [t for a, t in obs.stale_raised if a == faulty_arm and t >= onset]
                if stale:
                    row.hold_s = _max(row.hold_s, stale[0] - onset)
                any_hold = [(t, c) for a, c, t in obs.first_fault if a == faulty_arm and t >= onset]
                if any_hold:
                    row.first_hold_s = _max(row.first_hold_s, any_hold[0][0] - onset)
                    row.hold_samples.append(any_hold[0][0] - onset)
                    row.hold_codes.append(any_hold[0][1])
                else:
                    row.unheld_freezes += 1
            if spec.off_path and truth.left is not None:
                row.departures += 1
                raised = [
                    t for a, c, t in obs.first_fault if a == faulty_arm and c == "left_reservation"
                ]
                if raised:
                    row.first_hold_s = _max(row.first_hold_s, raised[0] - truth.left)
                    row.hold_samples.append(raised[0] - truth.left)
                    row.hold_codes.append("left_reservation")
                else:
                    row.undetected += 1
            problems = []
            if res.collisions:
                problems.append(f"collisions={res.collisions}")
            if res.invariant_violations and not spec.off_path:
                problems.append(f"invariant_violations={res.invariant_violations}")
            if lost:
                problems.append("lost=" + ",".join(sorted(c for _, c in lost)))
            if spec.off_path and truth.left is not None and not raised:
                problems.append("left its reservation undetected")
            if problems and not row.first_problem:
                row.first_problem = f"seed {seed + i}: " + " ".join(problems)
                if res.first_violation and not spec.off_path:
                    row.first_problem += f" ({res.first_violation})"
        rows.append(row)
        if progress is not None:
            progress(len(rows), len(matrix), spec.name)
    return rows


def _both(
    a: Callable[[Action, float], None], b: Callable[[Action, float], None]
) -> Callable[[Action, float], None]:
    def both(act: Action, now: float) -> None:
        a(act, now)
        b(act, now)

    return both


def _fmt_s(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def _latched(r: FaultRow) -> str:
    codes = sorted({x.split(":", 1)[1] for x in r.latched})
    return ", ".join(f"{c} ×{sum(x.endswith(':' + c) for x in r.latched)}" for c in codes) or "-"


def format_table(rows: list[FaultRow]) -> str:
    """The matrix as a Markdown table."""
    head = (
        "| fault | runs | accepted | done | failed | held | lost | collisions | invariant viol. "
        "| stalls | fault→hold worst / median (s) | fault→stale (s) | longest stale (s) "
        "| latched faults |"
    )
    lines = [head, "|" + "---|" * 14]
    if any(r.guard for r in rows):
        lines.insert(
            0,
            "guarded rows: fault→hold is from each onset (hold rows: each pause sent) until the "
            "affected arm stood still (ground truth)\n",
        )
    for r in rows:
        hold = "n/a"
        if r.first_hold_s is not None:
            hold = f"{r.first_hold_s:.2f} / {_fmt_s(r.median_hold_s)}"
        viol = f"{r.invariant_violations}"
        if r.departures:
            viol += f" ({r.departures} runs strayed)"
        runs = f"{r.runs} ({r.triggered} triggered)" if r.guard else f"{r.runs}"
        name = r.fault if r.judged else f"{r.fault} (measured, not judged)"
        lines.append(
            f"| {name} | {runs} | {r.accepted} | {r.done} | {r.failed} | {r.held} "
            f"| {r.lost} | {r.collisions} | {viol} | {r.stalls} "
            f"| {hold} | {_fmt_s(r.hold_s)} | {r.longest_stale_s:.2f} "
            f"| {_latched(r)} |"
        )
    return "\n".join(lines)


def is_off_path(row: FaultRow) -> bool:
    """True for a row of a controller that leaves the modelled path."""
    return row.fault.startswith("off-path")


def all_kept(rows: list[FaultRow]) -> bool:
    """True when every row kept the safety promises: no collision, no lost command, and no
    invariant violation on the link faults; on the off-path faults (where the controller
    itself leaves the reservation, by construction) every departure was followed by a
    ``left_reservation`` Fault.  (A freeze of an arm that does not move needs no hold:
    ``unheld_freezes`` is reported, not judged; so are the rows outside the guarded basis,
    :attr:`FaultRow.judged` False.)"""
    return all(
        r.collisions == 0
        and r.lost == 0
        and (r.undetected == 0 if is_off_path(r) else r.invariant_violations == 0)
        for r in rows
        if r.judged
    )


__all__ = [
    "FaultRow",
    "FaultSpec",
    "all_kept",
    "default_specs",
    "deviation_for",
    "fault_matrix",
    "format_table",
    "guarded_specs",
    "is_off_path",
]
