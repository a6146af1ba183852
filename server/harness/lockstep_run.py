"""Run per-arm command programs through the planner and the lockstep simulator.

The loop, in virtual time, one sampling period at a time: the simulator advances, its events
(feedback, done, failed, collisions) go to the planner in time order, the planner's releases
go to the simulator's controllers, and the planner is ticked.  Applications are modelled as
submitting their whole program at their start time, except commands that wait for another
arm's task-finished flag (work priority, paper §3.4), which are submitted when that flag comes.

Ground truth comes from the simulator (MuJoCo contacts and clearance); the planner's
invariants are checked against the *true* configurations after every step.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import Command, PtpMove, TaskEnd
from cospace.protocol.planner_events import Done, Failed, Rejected, TaskDone, Waiting
from cospace.robots.cell import CellConfig
from cospace.server.core import put_back
from cospace.server.core.actions import Action, Authorize, Hold, Notify, Release, Resume, Stop
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods.base import Method
from cospace.server.core.methods.guarded import Guarded
from cospace.server.core.planner import Planner
from cospace.server.core.probe import OccupancyProbe
from cospace.sim_backend import sim_events
from cospace.sim_backend.controller import PathDeviation
from cospace.sim_backend.lockstep import FeedbackFaults, LockstepSim
from cospace.sim_backend.realtime import RealtimeSim

OVERRUN_TOLERANCE = 1e-6
"""Path (m) an arm may be seen past its authority limit before it counts (rounding)."""
STOP_REGION_STRIDE = 4
"""Every how many samples of an arm's true stop region the ground truth checks (samples are
``max_speed * dt`` = 1 mm apart at the paper cell's 100 mm/s, so 4 mm)."""

CLOCK_PROBE_S = 1.0
"""How often (s) the run measures a round trip to each controller, as the daemon does
(``server/daemon/controller_link.py``); in lockstep the controllers' clock is the planner's."""

PUT_TOLERANCE = 0.01
"""Joint distance (rad, max-norm) from the pose an arm was last put at beyond which it counts
as not having ended there (the controller's IK tolerance and end-of-motion settling are far
smaller; a step-aside is 25 mm or more)."""

TAKEN = "its pose is taken by"
"""In :attr:`RunResult.displaced_at_end`: another arm's final pose overlaps the arm's own."""
CLOSED = "no way back found"
"""In :attr:`RunResult.displaced_at_end`: the planner searched the final cell and found no free
way back, every way held by arms standing at their own last commanded poses."""

FloatArray = npt.NDArray[np.float64]


class LinkFaults(Protocol):
    """Faults of the links between the planner and the controllers, and of the planner itself,
    injected into :func:`run_programs` (``cospace verify faults`` guarded rows).  Every time is
    s of simulated time."""

    def drops_report(self, arm: str, now: float) -> bool:
        """True: ``arm``'s report arriving at ``now`` is lost on the way to the planner."""

    def cuts_orders(self, arm: str, now: float) -> bool:
        """True: orders to ``arm``'s controller sent at ``now`` do not reach it.  Movement
        authorities, holds and resumes are lost; releases and stops reach it once the link
        is back (a connection that survived the cut delivers them late, in order)."""

    def planner_stalled(self, now: float) -> bool:
        """True: the planner does not run at ``now`` (a stalled daemon): what the controllers
        report waits, and is handled, in order, when it runs again."""


@dataclass(frozen=True)
class ProgramStep:
    """One command of an arm's program; ``after`` names ``(arm, task)`` flags it waits for."""

    command: Command
    after: tuple[tuple[str, str], ...] = ()


@dataclass
class ChartBox:
    """One executed controller command: who, what, from when to when (s)."""

    arm: str
    label: str
    origin: str
    t_start: float
    t_end: float


@dataclass
class RunResult:
    """What one run measured."""

    method: str
    makespan: float
    completed: bool
    collisions: int
    min_clearance_m: float
    waiting_positions: int
    step_asides: int
    invariant_violations: int
    failed: list[str] = field(default_factory=list)
    failed_codes: list[str] = field(default_factory=list)
    """The code of each of :attr:`failed` (``unreachable``, ``deadlock``, ``failed`` for a
    controller's ...), in the same order."""
    rejected: list[str] = field(default_factory=list)
    chart: list[ChartBox] = field(default_factory=list)
    first_violation: str = ""
    realtime_factor: float = math.inf
    commands_done: int = 0
    deadlock_failures: int = 0
    """Commands failed because their deadlock stayed unresolved (code ``deadlock``)."""
    holds: int = 0
    """Holds the planner issued (``guarded``)."""
    resumes: int = 0
    guarded_releases: int = 0
    strays: int = 0
    """Held arms the guard stopped for straying from the declared stop profile (a hold late or
    ignored, motion while held: ``guarded``)."""
    max_overrun_m: float = 0.0
    """Largest distance an arm was ever past its movement authority (ground truth)."""
    left_waiting: dict[str, str] = field(default_factory=dict)
    """For a run that did not complete: per arm whose program did not finish, what it was left
    waiting for (the command and the planner's last ``waiting`` reason, or the task flags its
    next command waits for)."""
    returns: int = 0
    """Displaced arms the planner sent back to their last commanded pose."""
    displaced_at_end: list[str] = field(default_factory=list)
    """Arms that did not end at their last commanded pose (ground truth: the true pose where
    the arm's last completed application motion left it, or where its last failed one stopped,
    or its start), with the distance (rad, max-norm) and why: when another arm's final pose
    overlaps it (the cell model's occupancy of both), :data:`TAKEN` that arm; else, when the
    planner's own search of the final cell finds no free way back and every way is held by arms
    standing at their own last commanded poses (:func:`~cospace.server.core.put_back.closed_by`),
    :data:`CLOSED` and those arms; else, when the planner does not count the arm displaced,
    that."""


def run_programs(
    config: CellConfig,
    cell: CellModel,
    method: Method,
    programs: dict[str, list[ProgramStep]],
    q_start: dict[str, FloatArray],
    *,
    start_times: dict[str, float] | None = None,
    t_max: float = 300.0,
    faults: FeedbackFaults | None = None,
    check_invariants: bool = True,
    feedback_delay_s: float | None = None,
    on_action: Callable[[Action, float], None] | None = None,
    deviations: dict[str, PathDeviation] | None = None,
    on_step: Callable[[float, LockstepSim, Planner], bool] | None = None,
    link: LinkFaults | None = None,
) -> RunResult:
    """Run ``programs`` (per arm) from ``q_start`` with ``method``; returns the measurements.

    ``feedback_delay_s`` overrides the cell's feedback delay (s); ``on_action``, if given, sees
    every planner action with the time (s) it was produced; ``deviations`` makes arms'
    controllers leave the modelled path; ``on_step``, if given, is called after every sampling
    step with the time (s), the simulator (ground truth) and the planner, and ends the run
    early by returning True (the run then counts as not completed unless it was); ``link``
    injects faults of the links and of the planner (:class:`LinkFaults`).
    """
    planner = Planner(cell, method)
    guarded = isinstance(method, Guarded)
    sim_class = RealtimeSim if guarded else LockstepSim
    sim = sim_class(
        config, q_start, feedback_delay_s=feedback_delay_s, faults=faults, deviations=deviations
    )
    realtime = sim if isinstance(sim, RealtimeSim) else None
    guard_truth = _GuardTruth(cell)
    dt = config.timing.sampling_period_s
    start_times = start_times or {}
    pending: dict[str, list[ProgramStep]] = {a: list(p) for a, p in programs.items()}
    flags: set[tuple[str, str]] = set()
    labels: dict[tuple[str, str], tuple[str, str]] = {}
    open_box: dict[str, tuple[str, float]] = {}
    chart: list[ChartBox] = []
    held_since: dict[str, float] = {}
    """Arms the planner holds, and since when (s): ``hold`` boxes of the chart."""
    app_ids = {
        a: {s.command.id for s in p if not isinstance(s.command, TaskEnd)}
        for a, p in programs.items()
    }
    done_ids: dict[str, set[str]] = {a: set() for a in programs}
    failed: list[str] = []
    failed_codes: list[str] = []
    rejected: list[str] = []
    violations = 0
    first_violation = ""
    last_done = 0.0
    waiting: dict[str, Waiting] = {}
    """Per arm, the planner's last ``waiting`` event for a command not yet done."""
    released_app: set[tuple[str, str]] = set()
    put_true: dict[str, FloatArray | None] = {}
    """Per arm, the true pose its application last put it at (None: a released motion of
    its failed, and it stands where it stopped)."""

    late_orders: list[Action] = []
    """Releases and stops sent over a cut link, delivered once it is back."""

    def handle(actions: list[Action], now: float) -> None:
        for act in actions:
            if on_action is not None:
                on_action(act, now)
            if (
                link is not None
                and isinstance(act, (Release, Authorize, Hold, Stop, Resume))
                and link.cuts_orders(act.arm, now)
            ):
                if isinstance(act, (Release, Stop)):
                    late_orders.append(act)
                continue
            deliver(act, now)

    def deliver(act: Action, now: float) -> None:
        nonlocal last_done
        if isinstance(act, Release):
            cmd = act.command
            origin = cmd.origin if isinstance(cmd, PtpMove) else "app"
            label = getattr(cmd, "label", "") or cmd.id
            labels[(act.arm, cmd.id)] = (label, origin)
            if origin == "app":
                released_app.add((act.arm, cmd.id))
            sim.send(act.arm, cmd, now)
        elif realtime is not None and isinstance(act, Authorize):
            realtime.arm_controllers[act.arm].authorize(act.cmd_id, act.limit, act.expires)
        elif realtime is not None and isinstance(act, Hold):
            realtime.arm_controllers[act.arm].pause()
            held_since.setdefault(act.arm, now)
        elif realtime is not None and isinstance(act, Stop):
            realtime.arm_controllers[act.arm].stop()  # the motion is reported failed
        elif realtime is not None and isinstance(act, Resume):
            realtime.arm_controllers[act.arm].resume()
            if act.arm in held_since:
                chart.append(ChartBox(act.arm, "H", "hold", held_since.pop(act.arm), now))
        elif isinstance(act, Notify):
            ev = act.event
            if isinstance(ev, TaskDone):
                flags.add((act.arm, ev.task))
            elif isinstance(ev, Waiting):
                waiting[act.arm] = ev
            elif isinstance(ev, Done) and ev.cmd_id in app_ids.get(act.arm, set()):
                done_ids[act.arm].add(ev.cmd_id)
                last_done = max(last_done, now)
                if ev.cmd_id in moves.get(act.arm, set()):
                    put_true[act.arm] = sim.q(act.arm).copy()
            elif isinstance(ev, Failed):
                failed.append(f"{act.arm}:{ev.cmd_id}: {ev.reason}")
                failed_codes.append(str(ev.code))
                done_ids[act.arm].add(ev.cmd_id)
                if (act.arm, ev.cmd_id) in released_app:
                    put_true[act.arm] = None
            elif isinstance(ev, Rejected):
                rejected.append(f"{act.arm}:{ev.cmd_id}: {ev.reason}")
                done_ids[act.arm].add(ev.cmd_id)

    def feed_programs(now: float) -> None:
        for arm, steps in pending.items():
            if now + 1e-9 < start_times.get(arm, 0.0):
                continue
            while steps and all(f in flags for f in steps[0].after):
                handle(planner.submit(arm, steps.pop(0).command, now), now)

    def process(ev: sim_events.SimEvent, now: float) -> None:
        if isinstance(ev, sim_events.Feedback):
            # numbered by measurement instant k (seq k + 1; the start report is 0); a
            # controller event at instant k comes before that instant's measurement
            seq = round(ev.t_measured / dt) + 1
            handle(planner.feedback(ev.arm, ev.q, now, seq=seq, t_controller=ev.t_measured), now)
        elif isinstance(ev, sim_events.Started):
            path = sim.planned_path(ev.arm)
            if path is not None and len(path):  # its true configurations, in one batch
                cell.arms[cell.arm_index(ev.arm)].kin.prefetch_sphere_centres(path)
            lab, origin = labels.get((ev.arm, ev.cmd_id), (ev.cmd_id, "app"))
            open_box[ev.arm] = (ev.cmd_id, ev.t_start)
        elif isinstance(ev, sim_events.Done):
            if ev.arm in open_box:
                cid, t0 = open_box.pop(ev.arm)
                lab, origin = labels.get((ev.arm, cid), (cid, "app"))
                chart.append(ChartBox(ev.arm, lab, origin, t0, ev.t))
            # reports measured before this instant (seq <= k) show the arm mid-motion
            done_seq = round(ev.t / dt)
            handle(planner.motion_done(ev.arm, ev.cmd_id, now, seq=done_seq), now)
        elif isinstance(ev, sim_events.Failed):
            open_box.pop(ev.arm, None)
            fail_seq = round(ev.t / dt)
            handle(planner.motion_failed(ev.arm, ev.cmd_id, ev.reason, now, fail_seq), now)

    def check(now: float) -> None:
        """The planner's invariants against the true configurations (and the guard's)."""
        nonlocal violations, first_violation
        problems = planner.check_invariants({a.name: sim.q(a.name) for a in config.arms})
        if realtime is not None:
            problems += guard_truth(realtime, planner, now)
        if problems:
            violations += 1
            if not first_violation:
                first_violation = f"t={now:.2f}s: " + "; ".join(problems)

    backlog: list[sim_events.SimEvent] = []
    """What the controllers reported while the planner was stalled (``link``)."""

    moves = {
        a: {s.command.id for s in p if isinstance(s.command, PtpMove)} for a, p in programs.items()
    }
    for arm in config.arms:
        put_true[arm.name] = sim.q(arm.name).copy()
        # the controllers' clock is the simulation's: a round trip bounds the offset to 0
        handle(planner.clock_round_trip(arm.name, 0.0, 0.0, 0.0), 0.0)
        handle(planner.feedback(arm.name, sim.q(arm.name), 0.0, seq=0, t_controller=0.0), 0.0)
    feed_programs(0.0)
    clock_every = max(1, round(CLOCK_PROBE_S / dt))
    k = 0
    finished = False
    while k * dt < t_max:
        k += 1
        now = k * dt
        arrived = sim.advance(now)
        if link is not None:
            arrived = [
                ev
                for ev in arrived
                if not (isinstance(ev, sim_events.Feedback) and link.drops_report(ev.arm, now))
            ]
            if late_orders and not link.planner_stalled(now):
                for act in [a for a in late_orders if not link.cuts_orders(a.arm, now)]:
                    late_orders.remove(act)
                    deliver(act, now)
            if link.planner_stalled(now):
                backlog.extend(arrived)
                if check_invariants and planner.method.reserves:
                    check(now)
                if on_step is not None and on_step(now, sim, planner):
                    break
                continue
            arrived = backlog + arrived
            backlog.clear()
        for ev in arrived:
            process(ev, now)
        if k % clock_every == 0:  # as the daemon probes each controller's clock
            for arm in config.arms:
                if link is None or not link.cuts_orders(arm.name, now):
                    handle(planner.clock_round_trip(arm.name, now, now, now), now)
        handle(planner.tick(now), now)
        feed_programs(now)
        if check_invariants and planner.method.reserves:
            check(now)
        if (
            all(not steps for steps in pending.values())
            and all(app_ids[a] <= done_ids[a] for a in programs)
            and sim.idle()
        ):
            finished = True
            break
        if on_step is not None and on_step(now, sim, planner):
            break
    stats = sim.stats
    left_waiting = (
        {}
        if finished
        else _left_waiting(programs, pending, done_ids, waiting, flags, labels_of(programs))
    )
    away: list[str] = []
    for arm in config.arms:
        put = put_true.get(arm.name)
        if put is None:
            continue
        d = float(np.max(np.abs(sim.q(arm.name) - put)))
        if d > PUT_TOLERANCE:
            there = cell.occupancy(cell.arm_index(arm.name), put)
            taken = [
                o.name
                for o in config.arms
                if o.name != arm.name
                and np.intersect1d(
                    there, cell.occupancy(cell.arm_index(o.name), sim.q(o.name))
                ).size
            ]
            why = f" ({TAKEN} {', '.join(taken)})" if taken else ""
            rec = planner.arm(arm.name)
            closed = () if taken else put_back.closed_by(planner, rec)
            if closed:
                names = ", ".join(planner.arms[b].name for b in closed)
                why = (
                    f" ({CLOSED}: every way the planner tried meets {names}, standing at its "
                    "own last commanded pose)"
                )
            elif not taken and not put_back.displaced(rec):
                why = " (the planner does not count it displaced)"
            away.append(f"{arm.name} {d:.3f} rad from its last commanded pose{why}")
    return RunResult(
        method=method.name,
        makespan=last_done,
        completed=finished,
        collisions=stats.collisions,
        min_clearance_m=stats.min_clearance_m,
        waiting_positions=planner.stats.waiting_positions,
        step_asides=planner.stats.step_asides,
        deadlock_failures=planner.stats.deadlock_failures,
        invariant_violations=violations,
        failed=failed,
        failed_codes=failed_codes,
        rejected=rejected,
        chart=chart,
        first_violation=first_violation,
        realtime_factor=stats.realtime_factor,
        returns=planner.stats.returns,
        displaced_at_end=away,
        commands_done=sum(len(v) for v in done_ids.values()),
        holds=method.guard_stats.holds if isinstance(method, Guarded) else 0,
        resumes=method.guard_stats.resumes if isinstance(method, Guarded) else 0,
        guarded_releases=method.guard_stats.guarded_releases if isinstance(method, Guarded) else 0,
        strays=method.guard_stats.strays if isinstance(method, Guarded) else 0,
        max_overrun_m=max(
            (max(c.max_overrun, 0.0) for c in realtime.arm_controllers.values()), default=0.0
        )
        if realtime is not None
        else 0.0,
        left_waiting=left_waiting,
    )


def labels_of(programs: dict[str, list[ProgramStep]]) -> dict[str, str]:
    """Command id -> its label (the id when it has none), over every arm's program."""
    return {
        s.command.id: getattr(s.command, "label", "") or s.command.id
        for p in programs.values()
        for s in p
    }


def _left_waiting(
    programs: dict[str, list[ProgramStep]],
    pending: dict[str, list[ProgramStep]],
    done_ids: dict[str, set[str]],
    waiting: dict[str, Waiting],
    flags: set[tuple[str, str]],
    labels: dict[str, str],
) -> dict[str, str]:
    """Per arm whose program did not finish, what it was left waiting for (see
    :attr:`RunResult.left_waiting`)."""
    out: dict[str, str] = {}
    for arm, steps in programs.items():
        submitted = steps[: len(steps) - len(pending[arm])]
        open_ = [
            s.command.id
            for s in submitted
            if not isinstance(s.command, TaskEnd) and s.command.id not in done_ids[arm]
        ]
        if open_:
            cid = open_[0]
            w = waiting.get(arm)
            why = ""
            if w is not None and w.cmd_id == cid:
                by = f" (blocked by {', '.join(w.blocked_by)})" if w.blocked_by else ""
                why = f": {w.reason}{by}"
            out[arm] = f"command {labels[cid]!r} ({cid}) not done{why}"
        elif pending[arm]:
            nxt = pending[arm][0]
            missing = [f"{a}:{t}" for a, t in nxt.after if (a, t) not in flags]
            out[arm] = (
                f"command {labels[nxt.command.id]!r} ({nxt.command.id}) never sent: it waits "
                f"for task {', '.join(missing)}"
            )
    return out


class _GuardTruth:
    """The guarded basis checked against the emulator's own trajectory and true stop data:
    no arm is past its movement authority, and the path each arm under a partial authority
    would still cover if a hold were issued now with the true latency (or the hold under way)
    lies in its reservation.  (An arm released whole holds its whole remaining sweep, which the
    reservation invariants already check.)

    The stop region is checked at every :data:`STOP_REGION_STRIDE`-th sample and its last one,
    at every step.  Each of those picks has an anchored proof of its own
    (:class:`~cospace.server.core.probe.OccupancyProbe`): from one step to the next a pick
    moves about as far as the arm did, so its grown anchor occupancy, once inside the
    reservation, proves the pick's occupancy inside without computing it; otherwise (no
    anchor within reach, or the grown set leaves the reservation) the pick's exact occupancy is
    computed and tested, as it always was.  The answers are those of the exact test."""

    def __init__(self, cell: CellModel) -> None:
        self.cell = cell
        self._probes: list[OccupancyProbe] = []
        """One probe per strided pick of a stop region, from its start."""
        self._last = OccupancyProbe(cell)
        """The probe of a stop region's last sample (where the arm would come to rest)."""

    def _probe(self, slot: int) -> OccupancyProbe:
        while len(self._probes) <= slot:
            self._probes.append(OccupancyProbe(self.cell))
        return self._probes[slot]

    def __call__(self, sim: RealtimeSim, planner: Planner, now: float) -> list[str]:
        """The violations at ``now`` (s), empty when none."""
        cell = self.cell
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
            held = partial(planner.table.contains, arm)
            last = len(region) - 1
            for i in range(0, len(region), STOP_REGION_STRIDE):
                probe = self._probe(i // STOP_REGION_STRIDE) if i < last else self._last
                occ = probe.occupancy_unless(arm, region[i], held)
                if occ is not None and not held(occ):
                    out.append(f"{name}'s true stop region leaves its reservation")
                    break
            else:
                if last % STOP_REGION_STRIDE:
                    occ = self._last.occupancy_unless(arm, region[last], held)
                    if occ is not None and not held(occ):
                        out.append(f"{name}'s true stop region leaves its reservation")
        return out
