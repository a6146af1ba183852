"""The planner: the pure, deterministic core between applications and controllers (§3.3).

``Planner(cell, method)`` keeps, per arm, the queue of commands from its application, the arm's
state (IDLE / BUSY / WAIT, :mod:`cospace.server.core.arm_state`), its last known configuration and
the common elements it holds (:class:`cospace.server.core.reservations.ReservationTable`).  It is
driven by four calls, each taking the current time ``now`` (s, any monotonic clock) and returning
the actions to carry out (:mod:`cospace.server.core.actions`):

- ``submit(arm, command, now)``: a command from the arm's application;
- ``feedback(arm, q, now, seq)``: joint angles reported by the arm's controller, with the
  report's sequence number (measurement order) when the controller numbers its reports;
- ``motion_done(arm, cmd_id, now, seq)`` / ``motion_failed(...)``: the controller finished a
  command; ``seq`` is the number of the last report measured before it finished, so that
  reports measured earlier (late on a slow link) are not mistaken for the arm's position;
- ``tick(now)``: periodic: feedback watchdogs, deadlock check, retry of waiting commands.

Which command may be released when is the job of the *method* (:mod:`cospace.server.core.methods`):
``none`` (release at once), ``interlock`` (paper §4.1) or ``allocation`` (paper §4.2, §5).

Safety rules kept here for every method that reserves elements:
- a motion is released only when every element of its sampled sweep is reserved by its arm;
- elements are freed only from a reported position (feedback) or a completed motion, never on
  a guess, a timeout or a dropped connection;
- nothing is released while any arm's position is unknown, nor for an arm whose feedback is
  stale (none arrives, or it stays frozen while a released motion should be moving), nor for
  anyone while an arm is outside its reservation (fail closed).

No clocks, sockets or threads: the same calls give the same actions, every run.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import (
    Command,
    ControllerCommand,
    Dwell,
    Gripper,
    Origin,
    PtpMove,
    TaskEnd,
)
from cospace.protocol.planner_events import (
    Accepted,
    ArmStateName,
    Displaced,
    Done,
    Failed,
    Fault,
    Held,
    PlannerEvent,
    RejectCode,
    Rejected,
    Resumed,
    Returned,
    Started,
    StateChanged,
    TaskDone,
    Waiting,
)
from cospace.server.core import intsets, put_back
from cospace.server.core.actions import Action, Notify, Release, Stop
from cospace.server.core.arm_state import HoldReason, Trigger, may_release, transition
from cospace.server.core.cell_model import CellModel, OutOfWorkspace
from cospace.server.core.feedback_clock import ClockMismatch, FeedbackClock
from cospace.server.core.paths import PathError, PathSweep
from cospace.server.core.probe import OccupancyProbe
from cospace.server.core.reservations import ReservationTable

if TYPE_CHECKING:
    from cospace.server.core.methods import Method

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

MAX_QUEUE = 256
"""Commands an arm's queue may hold; more are refused with ``queue_full``."""
OFF_PATH_TOLERANCE = 0.02
"""Joint-space distance (rad) from the modelled path beyond which feedback means the arm is
not where the planner thinks (checked together with the reservation itself)."""
DISAGREE_LIMIT = 3
"""Consecutive feedback reports outside the reservation before the arm is declared in fault
(one late or reordered report is not enough)."""
STAMP_WINDOW = 64
"""Report intervals over which the stamps' error is measured (:attr:`ArmRecord.stamp_error`)."""
FROZEN_EPS_RAD = 1e-7
"""Largest joint change (rad, max-norm) between two reports that still counts as *no change*.
A stuck link or encoder repeats the same numbers exactly; a moving arm changes by orders of
magnitude more per feedback period (one count of a 20-bit encoder is 6e-6 rad)."""


@dataclass
class ArmRecord:
    """Everything the planner knows about one arm (mutable; owned by the planner)."""

    index: int
    name: str
    state: ArmStateName = "IDLE"
    queue: deque[tuple[Command, float]] = field(default_factory=deque)
    q: FloatArray | None = None
    """Planner's belief of the configuration (rad): from feedback, or the end of the last motion."""
    t_feedback: float | None = None
    stale: bool = False
    fault: str | None = None
    disagree: int = 0
    inflight: ControllerCommand | None = None
    inflight_for: str = ""
    inflight_sweep: PathSweep | None = None
    progress: int = 0
    head_sweep: PathSweep | None = None
    head_wp_used: bool = False
    head_waiting_reported: bool = False
    idle_since: float = 0.0
    wait_since: float | None = None
    generated: int = 0
    last_q_target: FloatArray | None = None
    last_seq: int | None = None
    done_seq: int | None = None
    """Reports numbered up to this were measured before the last completion (or failure) and
    are superseded by it: never used as the arm's position."""
    link_up: bool = True
    q_report: FloatArray | None = None
    """The last report used (rad), to tell a moving arm from frozen feedback."""
    t_changed: float = 0.0
    """Planner time (s) of the last used report that differed from the one before it."""
    t_released: float = 0.0
    """Planner time (s) the command in flight was released."""
    moved: bool = False
    """A used report has shown the arm moving since the command in flight was released."""
    t_held_seen: float = -math.inf
    """Planner time (s) the frozen-feedback watchdog last found the arm held (by the method or
    paused): it counts from the end of a hold as from a release."""
    frozen: bool = False
    """``stale`` because reports stopped changing while a motion should be moving."""
    clock: FeedbackClock = field(default_factory=FeedbackClock)
    """The bound on the controller's clock offset (``server/core/feedback_clock.py``), from the
    round trips and the stamped reports."""
    t_report: float | None = None
    """Controller time (s) of the last used report, when the caller gave one: its age is then
    measured (:meth:`Planner.feedback_age`), not declared."""
    stamp_error: deque[float] = field(default_factory=lambda: deque(maxlen=STAMP_WINDOW))
    """How far (s) each of the last :data:`STAMP_WINDOW` report intervals (controller time)
    lay from a whole number of feedback periods: the measured bound on the stamps' error that
    :mod:`~cospace.server.core.brake_check` allows for."""
    clock_fault: bool = False
    """A ``clock_mismatch`` Fault is active: the offset is unknown until the next round trip."""
    clocked: bool = False
    """The caller gives this arm's reports or round trips the controller's time: its age is
    measured from then on (``inf`` whenever it cannot be), never declared again."""
    authorities: bool = True
    """The arm's controller enforces movement authorities (the emulator does; an endpoint that
    says otherwise in its ``hello`` reply gets no guarded release: whole-path only)."""
    put_q: FloatArray | None = None
    """Where the application last put the arm (rad): the end of its last completed motion, or
    where the arm was first seen (:mod:`cospace.server.core.put_back`)."""
    displaced_from: FloatArray | None = None
    """Where the arm stood (rad) when its latest step-aside took it away (a via point)."""
    return_sweep: PathSweep | None = None
    """The joint line back to :attr:`put_q` from where the arm stands (cached until it moves)."""
    via_sweep: PathSweep | None = None
    """The planned move to a via point for the head motion (its path from here does not exist)."""
    head_via_used: bool = False
    paused: bool = False
    """Its application paused the motion in flight (MCI ``pause``) and has not resumed it: its
    standing feedback is no freeze.  Cleared by ``resume`` or the motion's end."""
    return_via_tried: tuple[int, ...] | None = None
    """Reservation versions for which a way back around a standing arm was last searched."""
    came_by: list[tuple[FloatArray, FloatArray, bool]] = field(default_factory=list)
    """The planner's moves of the arm (step-asides, retreats, waiting positions) since its put
    pose, in order: start and end (rad) and whether it went on the tool line (True) or the
    joint line; retraced backwards by a return (:func:`~.put_back.retrace_way`)."""
    return_way: list[put_back.Via] | None = None
    """The way back around a standing arm the return follows (:func:`~.put_back.return_leg`)."""

    @property
    def head(self) -> Command | None:
        """The next command to run, if any."""
        return self.queue[0][0] if self.queue else None


@dataclass
class PlannerStats:
    """Counters for benches and charts."""

    waiting_positions: int = 0
    step_asides: int = 0
    releases: int = 0
    faults: int = 0
    deadlock_failures: int = 0
    """Waiting commands failed because their deadlock stayed unresolved (``deadlock_fail_s``)."""
    returns: int = 0
    """Displaced arms sent back to their last commanded pose (:mod:`.put_back`)."""
    via_points: int = 0
    """Moves to a via point for a target with no modelled path from a displaced pose."""


class Planner:
    """The collision avoidance planner (see module docstring).

    Args:
        cell: the cell model (arms, grid, partition).
        method: the release policy: ``NoAvoidance()``, ``Interlock()`` or ``Allocation()``.
    """

    def __init__(self, cell: CellModel, method: Method) -> None:
        self.cell = cell
        self.method = method
        self.arms = [ArmRecord(a.index, a.name) for a in cell.arms]
        self._by_name = {a.name: a for a in self.arms}
        self.table = ReservationTable(cell.grid.count)
        self.stats = PlannerStats()
        self.timing = cell.config.timing
        self.draining = False
        self.stale_after = self.timing.stale_feedback_s
        """Feedback older than this (s of planner time) holds the arm's releases; so does
        feedback that has not changed for this long while a released motion should move."""
        self.expect_still = self.timing.command_overhead_s + self.timing.feedback_delay_s
        """How long (s) after a release the reports may still show the arm standing: the
        controller's overhead before it moves plus the nominal feedback delay."""
        self._truth_probe = OccupancyProbe(cell)
        """Occupancy proofs for the configurations :meth:`check_invariants` is given."""
        self._checked: dict[int, tuple[bytes, int]] = {}
        """Per arm, the (configuration, reservation version) last found inside."""
        self._tracks: dict[int, _Track] = {}
        """Per arm, the data of locating its reports on its running motion's sweep."""
        method.attach(self)

    # ================================================================ public API
    def arm(self, name: str) -> ArmRecord:
        """The record of the arm named ``name`` (KeyError if unknown)."""
        return self._by_name[name]

    def submit(self, arm: str, command: Command, now: float) -> list[Action]:
        """Queue ``command`` from ``arm``'s application; returns Accepted/Rejected and releases."""
        rec = self._by_name[arm]
        out: list[Action] = []
        reason = self._validate(rec, command)
        if reason is not None:
            code, why = reason
            out.append(Notify(arm, Rejected(command.id, code, why)))
            return out
        rec.queue.append((command, now))
        out.append(Notify(arm, Accepted(command.id)))
        out.extend(self._dispatch(now))
        return out

    def feedback(
        self,
        arm: str,
        q: FloatArray,
        now: float,
        seq: int | None = None,
        t_controller: float | None = None,
    ) -> list[Action]:
        """Joint angles ``q`` (rad) reported by ``arm``'s controller, received at ``now``:
        :meth:`feedback_update` and, when it says so, :meth:`release_heads` (the same actions
        in the same order as one dispatch)."""
        out, due = self.feedback_update(arm, q, now, seq, t_controller)
        if due:
            out.extend(self.release_heads(now))
        return out

    def feedback_update(
        self,
        arm: str,
        q: FloatArray,
        now: float,
        seq: int | None = None,
        t_controller: float | None = None,
    ) -> tuple[list[Action], bool]:
        """The first part of :meth:`feedback`: the report taken in, the arm's progress, and
        the method's update (authorities extended and renewed, holds, resumes); returns its
        actions and whether :meth:`release_heads` is due now.  A shell that writes a hold the
        moment it has it calls the two apart, so the release of other arms' waiting heads
        does not delay it; decisions are those of :meth:`feedback`.

        Joint angles ``q`` (rad) reported by ``arm``'s controller, received at ``now``.

        ``t_controller``: the controller's time (s) of the measurement (``reportFeedback``'s
        ``t``).  With it, the report's age is measured (:meth:`feedback_age`; round trips from
        :meth:`clock_round_trip` bound the offset); a stamp that contradicts what was measured
        of the clock raises ``Fault(clock_mismatch)`` and leaves the age unknown (``inf``: a
        guarded arm is held) until the next round trip.

        ``seq``, when the controller numbers its reports in measurement order, lets duplicated
        or reordered reports be dropped (a report not newer than the last one used is
        ignored), and reports measured before the last completion (``motion_done(..., seq)``)
        be recognised as superseded: they prove the link is alive but are never used as the
        arm's position (nothing is freed from them, and they raise no ``left_reservation``).
        While the arm is held for frozen feedback, repeats of the frozen value are ignored
        too; the first report that differs ends the freeze.
        """
        rec = self._by_name[arm]
        qa = np.asarray(q, dtype=np.float64)
        out: list[Action] = []
        if qa.shape != (self.cell.arms[rec.index].kin.nq,) or not np.isfinite(qa).all():
            return out, False  # malformed report: ignored, never used to free anything
        if seq is not None:
            if rec.done_seq is not None and seq <= rec.done_seq:
                # measured before the last completion: the link is alive, the position is old
                rec.t_feedback = now
                if rec.stale and not rec.frozen:
                    out.extend(self._resume(rec, now))
                return out, False
            if rec.last_seq is not None and seq <= rec.last_seq:
                return out, False  # duplicate or out of order: already superseded
            rec.last_seq = seq
        rec.t_feedback = now
        if t_controller is not None:
            out.extend(self._stamped(rec, t_controller, now))
        unchanged = rec.q_report is not None and _same_q(qa, rec.q_report)
        if rec.frozen:
            if unchanged:
                return out, False  # the frozen value again: no information
            rec.frozen = False
        if rec.stale:
            out.extend(self._resume(rec, now, dispatch=False))
        if not unchanged:
            rec.t_changed = now
            if rec.q_report is not None:
                rec.moved = True
        rec.q_report = qa.copy()
        if rec.q is None:
            out.extend(self._first_position(rec, qa))
        elif rec.state == "BUSY" and rec.inflight_sweep is not None:
            out.extend(self._progress(rec, qa))
        else:
            out.extend(self._check_standing(rec, qa))
        self.method.on_update(now, out)  # the first part of _dispatch
        return out, True

    def _stamped(self, rec: ArmRecord, t_controller: float, now: float) -> list[Action]:
        """A used report measured at controller time ``t_controller``, arrived at ``now``."""
        rec.clocked = True
        try:
            rec.clock.report(t_controller, now)
        except (ClockMismatch, ValueError) as err:
            rec.clock = FeedbackClock(rec.clock.drift)  # unknown until the next round trip
            rec.t_report = None
            if rec.clock_fault:
                return []
            rec.clock_fault = True
            self.stats.faults += 1
            why = f"{err}: feedback age unknown until the next round trip"
            return [Notify(rec.name, Fault("clock_mismatch", why))]
        if rec.t_report is not None:
            gap = t_controller - rec.t_report
            period = self.timing.feedback_period_s
            whole = max(round(gap / period), 1) if period > 0 else 1
            rec.stamp_error.append(abs(gap - whole * period) if period > 0 else 0.0)
        rec.t_report = t_controller
        return []

    def clock_round_trip(
        self, arm: str, t_sent: float, t_controller: float, t_received: float
    ) -> list[Action]:
        """A request to ``arm``'s controller sent at planner time ``t_sent`` was answered with
        the controller's time ``t_controller`` and received at ``t_received`` (s): the clock
        offset's bound is tightened (:class:`~cospace.server.core.feedback_clock.FeedbackClock`).
        A contradiction raises ``Fault(clock_mismatch)`` and starts the bound afresh from this
        round trip; a round trip that agrees clears the fault."""
        rec = self._by_name[arm]
        rec.clocked = True
        out: list[Action] = []
        try:
            rec.clock.round_trip(t_sent, t_controller, t_received)
        except ClockMismatch as err:
            rec.clock = FeedbackClock(rec.clock.drift)
            rec.clock.round_trip(t_sent, t_controller, t_received)
            rec.t_report = None
            if not rec.clock_fault:
                rec.clock_fault = True
                self.stats.faults += 1
                why = f"{err}: the offset is measured afresh"
                out.append(Notify(rec.name, Fault("clock_mismatch", why)))
            return out
        if rec.clock_fault:
            rec.clock_fault = False
            out.append(Notify(rec.name, Fault("clock_mismatch", "clock agrees", active=False)))
        return out

    def feedback_age(self, rec: ArmRecord, now: float) -> float:
        """Upper bound (s) on the age at planner time ``now`` of ``rec``'s last used report.

        Measured when the reports carry the controller's time: ``now`` minus the earliest
        planner time the report can have been measured at (``inf`` before a round trip has
        bounded the offset, or after a ``clock_mismatch``).  A caller that gives reports no
        controller time (a test, an embedding without clocks) gets the declared bound: time
        since arrival plus ``timing.feedback_delay_s``."""
        if rec.t_report is not None:
            return max(0.0, now - rec.clock.measured_at(rec.t_report, now))
        if rec.clocked:
            return math.inf
        t_seen = rec.t_feedback if rec.t_feedback is not None else now
        return max(0.0, now - t_seen) + self.timing.feedback_delay_s

    def _resume(self, rec: ArmRecord, now: float, *, dispatch: bool = True) -> list[Action]:
        """Feedback is live again: clear the arm's ``stale`` hold (and release what may go)."""
        rec.stale = False
        out: list[Action] = [
            Notify(rec.name, Fault("stale_feedback", "feedback resumed", active=False))
        ]
        if dispatch:
            out.extend(self._dispatch(now))
        return out

    def _supersede(self, rec: ArmRecord, seq: int | None) -> None:
        """Reports numbered up to ``seq`` were measured before a completion or failure."""
        if seq is not None:
            rec.done_seq = seq if rec.done_seq is None else max(rec.done_seq, seq)

    def motion_done(
        self, arm: str, cmd_id: str, now: float, seq: int | None = None
    ) -> list[Action]:
        """The controller of ``arm`` finished command ``cmd_id``.

        ``seq``: the number of the last feedback report measured before the command finished
        (None if unknown).  Reports numbered up to it show the arm before the end of the
        motion; arriving after the completion (a slow link) they are ignored.
        """
        rec = self._by_name[arm]
        out: list[Action] = []
        if rec.inflight is None or rec.inflight.id != cmd_id:
            return out  # duplicate or unknown completion: ignored
        self._supersede(rec, seq)
        cmd = rec.inflight
        sweep = rec.inflight_sweep
        outside = self.method.done_outside(rec, now)
        if outside is not None and rec.fault is None:
            rec.fault = f"left reservation: {outside}"
            self.stats.faults += 1
            out.append(Notify(arm, Fault("left_reservation", rec.fault + "; all releases held")))
        if sweep is not None:
            rec.q = sweep.q[-1].copy()
            if self.method.reserves:
                self.table.keep_only(rec.index, self._standing_keep(rec.index, rec.q))
        rec.inflight = None
        rec.inflight_sweep = None
        rec.progress = 0
        rec.disagree = 0
        rec.paused = False
        self._set_state(rec, "done", out, now)
        self.method.on_done(rec, cmd, now)
        origin = cmd.origin if isinstance(cmd, PtpMove) else "app"
        if isinstance(cmd, PtpMove):
            rec.return_sweep = None
            rec.via_sweep = None
            if origin == "app" and rec.q is not None:
                rec.put_q = rec.q.copy()  # where the application put it: its own pose
                rec.displaced_from = None
                put_back.forget_way(rec)
            elif origin == "return" and not put_back.displaced(rec):
                rec.displaced_from = None
                put_back.forget_way(rec)
                out.append(Notify(arm, Returned(cmd.id)))
            elif origin == "return":
                put_back.retraced(rec)
        if origin == "app" and rec.queue and rec.queue[0][0].id == rec.inflight_for:
            rec.queue.popleft()
            self._new_head(rec)
            out.append(Notify(arm, Done(rec.inflight_for)))
        else:
            rec.head_sweep = None  # the arm moved: re-plan the head from here
            if rec.inflight_for == cmd.id:
                # a planner motion serving no command of the application (an idle arm's
                # step-aside): it was announced as Started under its own id, so it ends under
                # it; one serving a command (a WP, a waiting arm's step-aside) ends with it
                out.append(Notify(arm, Done(cmd.id)))
        out.extend(self._dispatch(now))
        return out

    def _standing_keep(self, arm: int, q: FloatArray) -> IntArray:
        """What an arm that ended a motion at (modelled) ``q`` keeps: its occupancy there and,
        of what it holds, its standing shell (:meth:`CellModel.standing_shell`, 0.5 mm more).

        The controller ends a few µm (its IK tolerance) from the modelled end; an element
        grazed by a sphere can flip in or out over that.  The end segment of the sweep reserved
        at least SWEEP_MARGIN around the end pose, so keeping the held part of that shell is
        always possible and covers the difference.
        """
        occ = self.cell.occupancy(arm, q)
        held = intsets.intersect(self.cell.standing_shell(arm, q), self.table.of(arm))
        return intsets.union(occ, held)

    def motion_failed(
        self, arm: str, cmd_id: str, reason: str, now: float, seq: int | None = None
    ) -> list[Action]:
        """The controller of ``arm`` could not complete ``cmd_id``.

        The arm's position is then uncertain, so its reservation is kept whole until fresh
        feedback says where it stands; the application command it served fails.  ``seq`` as
        in :meth:`motion_done`: reports measured before the failure do not count as fresh.
        """
        rec = self._by_name[arm]
        out: list[Action] = []
        if rec.inflight is None or rec.inflight.id != cmd_id:
            return out
        self._supersede(rec, seq)
        for_cmd = rec.inflight_for
        if isinstance(rec.inflight, PtpMove) and rec.inflight.origin == "app":
            # the application's own motion stopped somewhere on its way: where it is read
            # back standing becomes its pose (it knows from the failure); a planner move that
            # failed leaves the arm displaced from the pose it had
            rec.put_q = None
            rec.displaced_from = None
        put_back.forget_way(rec)  # it stands somewhere on the way: read back, not known
        rec.return_sweep = None
        rec.via_sweep = None
        rec.inflight = None
        rec.inflight_sweep = None
        rec.paused = False
        rec.q = None if self.method.reserves else rec.q
        self._set_state(rec, "failed", out, now)
        self.method.on_failed(rec, now)
        if rec.queue and rec.queue[0][0].id == for_cmd:
            rec.queue.popleft()
        self._new_head(rec)
        out.append(Notify(arm, Failed(for_cmd, "failed", f"controller: {reason}")))
        out.extend(self._dispatch(now))
        return out

    def cancel_queued(self, arm: str, now: float, reason: str) -> list[Action]:
        """Fail every command of ``arm`` not yet released (``stop``, application gone).

        The command in flight, if any, is left to finish: a released motion cannot be taken
        back, and nothing it reserved is freed except from feedback or its completion.
        """
        rec = self._by_name[arm]
        out: list[Action] = []
        keep: deque[tuple[Command, float]] = deque()
        for cmd, t in rec.queue:
            if rec.inflight is not None and cmd.id == rec.inflight_for:
                keep.append((cmd, t))
                continue
            out.append(Notify(arm, Failed(cmd.id, "failed", reason)))
        rec.queue = keep
        if not keep:
            self._new_head(rec)
        if not keep and rec.state == "WAIT":
            self._set_state(rec, "queue_empty", out, now)
        out.extend(self._dispatch(now))
        return out

    def drain(self, now: float, reason: str = "planner shutting down") -> list[Action]:
        """Stop releasing for good and fail every queued command (graceful shutdown, tier 2)."""
        self.draining = True
        out: list[Action] = []
        for rec in self.arms:
            out.extend(self.cancel_queued(rec.name, now, reason))
        return out

    def app_paused(self, arm: str, paused: bool, now: float, reason: str = "") -> list[Action]:
        """``arm``'s application paused (``paused``) or resumed its motion in flight at the
        controller.  A paused arm stands with its whole remaining sweep reserved: its standing
        feedback is not frozen feedback.  Paused, the application is told ``Held`` (with
        ``reason``); resumed, ``Resumed``.  Nothing is released or freed by either."""
        rec = self._by_name[arm]
        if rec.inflight is None:
            rec.paused = False
            return []
        rec.paused = paused
        if paused:
            return [Notify(arm, Held(rec.inflight_for, reason or "paused by its application"))]
        return [Notify(arm, Resumed(rec.inflight_for))]

    def link_lost(self, arm: str, now: float) -> list[Action]:
        """The connection to ``arm``'s controller dropped.

        Nothing is freed.  A command in flight has an unknown outcome: it fails, the arm's
        position becomes unknown (no arm is released until fresh feedback from a standing arm
        re-establishes it), and its whole reservation is kept until then.
        """
        rec = self._by_name[arm]
        out: list[Action] = []
        rec.link_up = False
        if rec.inflight is not None:
            out.extend(self.motion_failed(arm, rec.inflight.id, "controller link lost", now))
        out.append(Notify(arm, Fault("controller_failed", "controller link lost: releases held")))
        return out

    def link_restored(self, arm: str, now: float) -> list[Action]:
        """The connection to ``arm``'s controller is back (its feedback will follow)."""
        rec = self._by_name[arm]
        rec.link_up = True
        out: list[Action] = [
            Notify(arm, Fault("controller_failed", "controller link restored", active=False))
        ]
        # a new connection may be a new controller process or a rebooted controller, whose
        # clock starts afresh: its offset is measured again, from the hello's round trip on
        rec.clock = FeedbackClock(rec.clock.drift)
        rec.t_report = None
        rec.stamp_error.clear()
        if rec.clock_fault:
            rec.clock_fault = False
            out.append(Notify(arm, Fault("clock_mismatch", "a new connection", active=False)))
        out.extend(self._dispatch(now))
        return out

    def tick(self, now: float) -> list[Action]:
        """Periodic work: the feedback watchdogs, deadlock handling, waiting commands.

        Two watchdogs set an arm ``stale`` (its releases held, ``Fault(stale_feedback)``):
        no report has arrived for ``stale_after`` s; or, while a released motion should be
        moving, the reports have not changed for ``stale_after`` s (frozen feedback; counted
        from the last change, or from the release plus :attr:`expect_still` if none was seen).
        """
        out: list[Action] = []
        for rec in self.arms:
            if rec.stale or rec.t_feedback is None:
                continue
            if now - rec.t_feedback > self.stale_after:
                why = f"no feedback for {now - rec.t_feedback:.3f} s: releases held"
            elif self._frozen(rec, now):
                rec.frozen = True
                since = rec.t_changed if rec.moved else rec.t_released
                why = (
                    f"feedback frozen: no change for {now - since:.3f} s while "
                    f"{rec.inflight_for} should be moving: releases held"
                )
            else:
                continue
            rec.stale = True
            self.stats.faults += 1
            out.append(Notify(rec.name, Fault("stale_feedback", why)))
        out.extend(self._dispatch(now))
        self.method.on_tick(now, out)
        return out

    def _frozen(self, rec: ArmRecord, now: float) -> bool:
        """True when ``rec``'s reports show no change although its motion should be moving."""
        sweep = rec.inflight_sweep
        if (
            rec.state != "BUSY"
            or not isinstance(rec.inflight, PtpMove)
            or sweep is None
            or rec.q_report is None
        ):
            return False
        if self.method.holds(rec, now) or rec.paused:
            rec.t_held_seen = now
            return False
        since = rec.t_changed if rec.moved else rec.t_released + self.expect_still
        # a hold just lifted: the arm gets the time to start again that a release gets
        since = max(since, rec.t_held_seen + self.expect_still)
        if now - since <= self.stale_after:
            return False
        # standing at the end of the path, waiting for the controller's done, is no freeze
        return float(np.max(np.abs(rec.q_report - sweep.q[-1]))) > OFF_PATH_TOLERANCE

    # ------------------------------------------------------------- introspection
    def reservation(self, arm: str) -> IntArray:
        """Flat indices of the elements ``arm`` holds."""
        return self.table.of(self._by_name[arm].index)

    def holds_of(self, rec: ArmRecord, now: float) -> frozenset[HoldReason]:
        """Why ``rec`` may not be released now (empty: it may; :mod:`~cospace.server.core.
        arm_state`), the method's own hold included."""
        holds = self._arm_holds(rec, self._cell_holds())
        if self.method.holds(rec, now):
            holds |= {"held"}
        return holds

    def _cell_holds(self) -> frozenset[HoldReason]:
        """The holds every arm has now because of the cell (some arm unknown or in fault, the
        planner draining)."""
        reasons: set[HoldReason] = set()
        if self.draining:
            reasons.add("draining")
        if self.method.reserves:
            for rec in self.arms:
                if rec.q is None:
                    reasons.add("position_unknown")
                if rec.fault is not None:
                    reasons.add("fault")
        return frozenset(reasons)

    @staticmethod
    def _arm_holds(rec: ArmRecord, cell_holds: frozenset[HoldReason]) -> frozenset[HoldReason]:
        """``cell_holds`` and ``rec``'s own (stale or frozen feedback, link down)."""
        if not rec.stale and rec.link_up:
            return cell_holds
        own: set[HoldReason] = set(cell_holds)
        if rec.stale:
            own.add("frozen" if rec.frozen else "stale")
        if not rec.link_up:
            own.add("link_down")
        return frozenset(own)

    def holding_all(self) -> str | None:
        """Why no arm may be released now, or None (unknown positions, a fault)."""
        if not self.method.reserves:
            return None
        for rec in self.arms:
            if rec.q is None:
                return f"position of {rec.name} unknown"
            if rec.fault is not None:
                return f"{rec.name} in fault: {rec.fault}"
        return None

    def check_invariants(self, q_actual: dict[str, FloatArray] | None = None) -> list[str]:
        """Violations of the planner's invariants (empty when all hold).

        - each element has at most one owner (by construction of the owner array);
        - each arm's current occupancy (its believed configuration, or ``q_actual`` when the
          caller knows the true one) lies inside its own reservation.
        """
        problems: list[str] = []
        if not self.method.reserves:
            return problems
        for rec in self.arms:
            q = q_actual.get(rec.name) if q_actual is not None else rec.q
            if q is None:
                continue
            arm = rec.index
            # the same configuration against the same reservation: the same (good) answer
            seen = (np.asarray(q, dtype=np.float64).tobytes(), self.table.version(arm))
            if self._checked.get(arm) == seen:
                continue
            occ = self._truth_probe.occupancy_unless(arm, q, partial(self.table.contains, arm))
            if occ is None or self.table.contains(arm, occ):
                self._checked[arm] = seen
            else:
                o = self.table.owner[occ]
                bad = occ[o != rec.index]
                problems.append(
                    f"{rec.name}: {len(bad)} occupied elements outside its reservation "
                    f"(held by {sorted(set(int(v) for v in self.table.owner[bad]))})"
                )
        return problems

    # ================================================================ internals
    def _validate(self, rec: ArmRecord, command: Command) -> tuple[RejectCode, str] | None:
        if self.draining:
            return "failed", "the planner is shutting down"
        if len(rec.queue) >= MAX_QUEUE:
            return "queue_full", f"queue of {rec.name} holds {MAX_QUEUE} commands"
        if any(c.id == command.id for c, _ in rec.queue):
            return "bad_command", f"id {command.id!r} is already queued"
        if isinstance(command, (Gripper, Dwell)):
            if not math.isfinite(command.duration) or command.duration < 0:
                return "bad_command", "duration must be a finite number of seconds >= 0"
            return None
        if isinstance(command, TaskEnd):
            return None
        kin = self.cell.arms[rec.index].kin
        if command.q is not None:
            q = np.asarray(command.q, dtype=np.float64)
            if q.shape != (kin.nq,) or not np.all(np.isfinite(q)):
                return "bad_command", f"q must hold {kin.nq} finite joint angles (rad)"
            if not kin.within_limits(q):
                return "unreachable", "q is outside the joint limits"
            rec.last_q_target = q
            return None
        X = np.asarray(command.X_WT, dtype=np.float64)
        if X.shape != (4, 4) or not np.isfinite(X).all():
            return "bad_command", "X_WT must be a finite 4x4 homogeneous matrix (m)"
        R = X[:3, :3]
        # np.allclose(R.T @ R, I, atol=1e-6) and det R > 0, without their call overhead
        if not bool((np.abs(R.T @ R - _EYE3) <= _ORTHO_TOL).all()) or _det3(R) < 0:
            return "bad_command", "X_WT rotation is not orthonormal"
        beyond = self.cell.outside_reach(rec.index, X[:3, 3])
        if beyond is not None:  # before IK: a target 1e308 m away would only overflow there
            return "unreachable", beyond
        seed = rec.last_q_target if rec.last_q_target is not None else rec.q
        if seed is None:
            seed = self.cell.arms[rec.index].home_q
        res = kin.ik(X, seed)
        if res.q is None:
            res2 = kin.ik(X, self.cell.arms[rec.index].home_q)
            if res2.q is None:
                return "unreachable", res.reason
            res = res2
        assert res.q is not None
        why = self.cell.ews_violation(rec.index, kin.sphere_centres(res.q))
        if why is not None:
            return "out_of_workspace", why
        rec.last_q_target = res.q
        return None

    def _set_state(self, rec: ArmRecord, trigger: Trigger, out: list[Action], now: float) -> None:
        new = transition(rec.state, trigger)
        if new != rec.state:
            rec.state = new
            if new == "IDLE":
                rec.idle_since = now
            rec.wait_since = now if new == "WAIT" else None
            out.append(Notify(rec.name, StateChanged(new)))

    def _first_position(self, rec: ArmRecord, q: FloatArray) -> list[Action]:
        out: list[Action] = []
        if rec.put_q is None:
            rec.put_q = q.copy()
        rec.return_sweep = None
        rec.via_sweep = None
        if not self.method.reserves:
            rec.q = q.copy()
            return out
        occ = self.cell.occupancy(rec.index, q)
        blockers = self.table.blockers(rec.index, occ)
        if blockers:
            rec.fault = (
                "its position overlaps what "
                + ", ".join(self.arms[b].name for b in blockers)
                + " holds"
            )
            out.append(Notify(rec.name, Fault("left_reservation", rec.fault)))
            out.append(Stop(rec.name, rec.fault + ": stopped"))
            self.stats.faults += 1
            return out
        # keep whatever it held (e.g. after a failed motion) until it is seen standing
        self.table.reserve(rec.index, occ)
        if rec.state != "BUSY":
            self.table.keep_only(rec.index, occ)
        rec.q = q.copy()
        return out

    def _progress(self, rec: ArmRecord, q: FloatArray) -> list[Action]:
        """Free what the rest of the running motion no longer needs, from a reported position."""
        out: list[Action] = []
        sweep = rec.inflight_sweep
        assert sweep is not None
        track = self._tracks.get(rec.index)
        if track is None or track.sweep is not sweep:
            track = self._tracks[rec.index] = _Track(sweep)
        seg, dist = track.locate(q, rec.progress)
        arm = rec.index
        # exact occupancy: at feedback rate the arm moves too far between reports for the
        # anchored proofs of check_invariants to pay (measured: bench scale, feedback p50)
        occ = self.cell.occupancy(arm, q) if self.method.reserves else None
        inside = occ is None or self.table.contains(arm, occ)
        if dist > OFF_PATH_TOLERANCE or not inside:
            rec.disagree += 1
            if not inside or rec.disagree >= DISAGREE_LIMIT:
                out.extend(self._raise_left(rec, dist, inside))
            return out
        rec.disagree = 0
        if seg > rec.progress:
            rec.progress = seg
        if occ is not None:
            self.table.keep_only(arm, track.elements_from(rec.progress), occ)
        return out

    def _check_standing(self, rec: ArmRecord, q: FloatArray) -> list[Action]:
        out: list[Action] = []
        if not self.method.reserves or rec.q is None:
            return out
        if float(np.max(np.abs(q - rec.q))) <= OFF_PATH_TOLERANCE:
            rec.disagree = 0
            if rec.fault is not None and rec.fault.startswith("left"):
                pass  # a fault clears only by operator action
            return out
        occ = self.cell.occupancy(rec.index, q)
        rec.disagree += 1
        if not self.table.contains(rec.index, occ) or rec.disagree >= DISAGREE_LIMIT:
            out.extend(
                self._raise_left(
                    rec, float(np.max(np.abs(q - rec.q))), self.table.contains(rec.index, occ)
                )
            )
        return out

    def _raise_left(self, rec: ArmRecord, dist: float, inside: bool) -> list[Action]:
        if rec.fault is not None:
            return []
        where = "outside its reservation" if not inside else f"{dist:.3f} rad off its modelled path"
        rec.fault = f"left reservation: reported position {where}"
        self.stats.faults += 1
        # every other arm is held (the cell-wide fault hold); the straying arm itself is
        # stopped, so that it does not go on into space it has not reserved
        return [
            Notify(rec.name, Fault("left_reservation", rec.fault + "; all releases held")),
            Stop(rec.name, rec.fault + ": stopped"),
        ]

    # ------------------------------------------------------------------ dispatch
    def _dispatch(self, now: float) -> list[Action]:
        """Release what may be released now, arm by arm in order of their head's arrival."""
        out: list[Action] = []
        self.method.on_update(now, out)
        out.extend(self.release_heads(now))
        return out

    def release_heads(self, now: float) -> list[Action]:
        """The second part of a dispatch, after the method's update (its authorities and
        holds): every waiting head that may be released now, arm by arm in order of arrival;
        deadlock resolution; returns of displaced arms.  Called by :meth:`_dispatch`, and by
        a caller of :meth:`feedback_update` when it says a dispatch is due."""
        out: list[Action] = []
        cell_holds = self._cell_holds()
        progressed = True
        while progressed:
            progressed = False
            order = sorted(
                (rec for rec in self.arms if rec.queue and rec.state != "BUSY"),
                key=lambda r: (r.queue[0][1], r.index),
            )
            for rec in order:
                if rec.state == "BUSY" or not rec.queue:
                    continue
                head, _t = rec.queue[0]
                if not isinstance(head, PtpMove) and self._returns(rec):
                    # no marker, gripper command or dwell at a displaced pose: back first
                    if may_release(self._arm_holds(rec, cell_holds)) and self._try_return(
                        rec, head.id, out, now
                    ):
                        progressed = True
                    continue
                if isinstance(head, TaskEnd):
                    rec.queue.popleft()
                    self._new_head(rec)
                    out.append(Notify(rec.name, TaskDone(head.task)))
                    progressed = True
                    continue
                if not may_release(self._arm_holds(rec, cell_holds)):
                    continue
                if isinstance(head, (Gripper, Dwell)):
                    self._release(rec, head, head.id, None, out, now)
                    progressed = True
                    continue
                assert isinstance(head, PtpMove)
                if self._try_move(rec, head, out, now):
                    progressed = True
            if not progressed:
                progressed = self.method.resolve(now, out)
        for rec in self.arms:
            if not rec.queue and rec.state == "WAIT":
                self._set_state(rec, "queue_empty", out, now)
        for rec in self.arms:
            # an arm with nothing to do goes back where its application put it, once the way
            # is free (after every waiting arm had its turn: a return yields to them)
            if (
                not rec.queue
                and rec.state == "IDLE"
                and self._returns(rec)
                and may_release(self._arm_holds(rec, cell_holds))
            ):
                self._try_return(rec, None, out, now)
        return out

    def _new_head(self, rec: ArmRecord) -> None:
        """The head of ``rec``'s queue changed: forget what was planned for the old one."""
        rec.head_sweep = None
        rec.head_wp_used = False
        rec.head_waiting_reported = False
        rec.head_via_used = False
        rec.via_sweep = None

    def _returns(self, rec: ArmRecord) -> bool:
        """True when ``rec`` stands displaced and the method keeps reservations (a return is
        a motion like any other: its whole sweep reserved first)."""
        return self.method.reserves and rec.state != "BUSY" and put_back.displaced(rec)

    def needed_sweep(self, rec: ArmRecord) -> PathSweep | None:
        """What ``rec`` waits to run, as a sweep from where it stands: its head motion, the
        move to a via point for it, or its return (None: nothing planned)."""
        if rec.head_sweep is not None:
            return rec.head_sweep
        if rec.via_sweep is not None:
            return rec.via_sweep
        if rec.head is not None and not isinstance(rec.head, PtpMove) and self._returns(rec):
            return rec.return_sweep
        return None

    def _try_return(
        self, rec: ArmRecord, for_cmd: str | None, out: list[Action], now: float
    ) -> bool:
        """Release ``rec``'s return to its put pose if its whole line is free, it would not
        stand on a waiting arm's way (:func:`~cospace.server.core.put_back.yields_to_waiters`)
        and the method does not keep it aside between two moves (:meth:`Method.keeps_aside`);
        ``for_cmd``: the queued command it serves (a marker, gripper command or dwell), None
        for an arm with nothing queued.  Otherwise a served command waits (``Waiting``)."""
        if self.method.keeps_aside(rec.index):  # never with a command queued (for_cmd None)
            return False
        sweep, blockers, exists = put_back.return_leg(self, rec)
        if not exists:
            # no way back (every line leaves the workspace): the arm keeps this pose as its own
            assert rec.q is not None
            rec.put_q = rec.q.copy()
            rec.displaced_from = None
            put_back.forget_way(rec)
            out.append(
                Notify(
                    rec.name,
                    Displaced(
                        "",
                        "return",
                        "no way back to the last commanded pose: this pose is now the arm's own",
                    ),
                )
            )
            return False
        if sweep is not None and not blockers:
            blockers = put_back.yields_to_waiters(self, rec, sweep)
            if not blockers:
                move = self.planned_move(rec, sweep.q[-1], "return", "R")
                self.stats.returns += 1
                self._release(rec, move, for_cmd or move.id, sweep, out, now)
                return True
        if for_cmd is not None:
            if rec.state != "WAIT":
                self._set_state(rec, "blocked", out, now)
            if not rec.head_waiting_reported:
                rec.head_waiting_reported = True
                names = tuple(self.arms[b].name for b in blockers)
                why = (
                    f"returning to its last commanded pose first: the way needs {', '.join(names)}"
                )
                out.append(Notify(rec.name, Waiting(for_cmd, why, names)))
        return False

    def head_sweep(self, rec: ArmRecord) -> PathSweep:
        """Sweep of ``rec``'s head motion from where the arm stands (cached until it moves).

        An application's joint target (``movePTPJointAbs``, ``goHome``, ...) is modelled as
        a straight line in joint space, as controllers execute it, whatever the arm's path
        model; a tool-pose target follows the arm's path model.
        """
        head = rec.head
        assert isinstance(head, PtpMove) and rec.q is not None
        if rec.head_sweep is None:
            rec.head_sweep = self.cell.sweep(
                rec.index, rec.q, X_target=head.X_WT, q_target=head.q, joint_line=True
            )
        return rec.head_sweep

    def _try_move(self, rec: ArmRecord, head: PtpMove, out: list[Action], now: float) -> bool:
        if rec.q is None:
            return False
        if rec.via_sweep is not None:
            return self._go_via(rec, head, rec.via_sweep, out, now)
        try:
            sweep = self.head_sweep(rec) if self.method.needs_sweep else None
        except PathError as err:
            if self.method.reserves and not rec.head_via_used and put_back.displaced(rec):
                leg = put_back.via_point(self, rec, head)
                if leg is not None:
                    return self._go_via(rec, head, leg, out, now)
            rec.queue.popleft()
            self._new_head(rec)
            code: RejectCode = (
                "out_of_workspace" if isinstance(err, OutOfWorkspace) else "unreachable"
            )
            out.append(Notify(rec.name, Failed(head.id, code, str(err))))
            return True
        decision = self.method.decide(rec, head, sweep, now)
        if decision.go is not None:
            cmd, run_sweep = decision.go
            self._release(rec, cmd, head.id, run_sweep, out, now, reserve=decision.reserve)
            if cmd.origin == "wp":
                self.stats.waiting_positions += 1
                rec.head_wp_used = True
            return True
        if rec.state != "WAIT":
            self._set_state(rec, "blocked", out, now)
        if not rec.head_waiting_reported:
            rec.head_waiting_reported = True
            out.append(
                Notify(
                    rec.name,
                    Waiting(
                        head.id,
                        decision.reason,
                        tuple(self.arms[b].name for b in decision.blocked_by),
                    ),
                )
            )
        return False

    def _go_via(
        self, rec: ArmRecord, head: PtpMove, leg: PathSweep, out: list[Action], now: float
    ) -> bool:
        """Move ``rec`` along ``leg`` to the via point of ``head`` (whole leg reserved first), or
        wait for it; True if released."""
        rec.via_sweep = leg
        blockers = self.table.blockers(rec.index, leg.elements)
        if not blockers:
            move = self.planned_move(rec, leg.q[-1], "return", "R")
            rec.head_via_used = True
            self.stats.via_points += 1
            self._release(rec, move, head.id, leg, out, now)
            return True
        if rec.state != "WAIT":
            self._set_state(rec, "blocked", out, now)
        if not rec.head_waiting_reported:
            rec.head_waiting_reported = True
            names = tuple(self.arms[b].name for b in blockers)
            why = (
                "no modelled path to the target from where a step-aside left the arm: going "
                f"through the pose it was displaced from needs {', '.join(names)}"
            )
            out.append(Notify(rec.name, Waiting(head.id, why, names)))
        return False

    def _release(
        self,
        rec: ArmRecord,
        cmd: ControllerCommand,
        for_cmd: str,
        sweep: PathSweep | None,
        out: list[Action],
        now: float,
        reserve: IntArray | None = None,
    ) -> None:
        if isinstance(cmd, PtpMove) and cmd.origin != "app" and sweep is not None:
            cmd = _follow(cmd, sweep)
            if cmd.origin != "return":  # a planner move away from where it was put
                put_back.came_by(rec, sweep)
        if sweep is not None and self.method.reserves:
            # The rule every released motion obeys: its whole sweep is reserved first, or, for
            # a guarded release, what of it is free (the controller gets a movement authority
            # that ends before the first element another arm still holds).
            self.table.reserve(rec.index, sweep.elements if reserve is None else reserve)
        rec.inflight = cmd
        rec.inflight_for = for_cmd
        rec.inflight_sweep = sweep
        rec.progress = 0
        rec.disagree = 0
        rec.t_released = now
        rec.moved = False
        self.stats.releases += 1
        self._set_state(rec, "release", out, now)
        origin = cmd.origin if isinstance(cmd, PtpMove) else "app"
        target = None
        if origin != "app" and isinstance(cmd, PtpMove):
            # the waiting position / step-aside target, for observers (rad)
            end = sweep.q[-1] if sweep is not None else cmd.q
            target = tuple(float(v) for v in end) if end is not None else None
        out.append(Release(rec.name, cmd, for_cmd))
        out.append(Notify(rec.name, Started(for_cmd, cmd.id, origin, target)))
        self.method.on_release(rec, cmd, sweep, now, out)

    def release_step_aside(
        self, mover: ArmRecord, move: PtpMove, sweep: PathSweep, out: list[Action], now: float
    ) -> None:
        """Release ``mover``'s step-aside (or retreat) ``move`` along ``sweep``, its whole
        sweep reserved as for any motion.  A waiting mover then goes straight to its target
        from the new place (no second waiting position)."""
        for_cmd = mover.head.id if mover.head is not None else move.id
        self.stats.step_asides += 1
        if mover.state == "WAIT":
            mover.head_wp_used = True
        assert mover.q is not None
        mover.displaced_from = mover.q.copy()
        mover.via_sweep = None
        self._release(mover, move, for_cmd, sweep, out, now)
        why = (
            "the planner moves this arm aside to let another one pass; it goes back to its "
            "last commanded pose once the way is free, unless its next command comes first"
        )
        out.append(Notify(mover.name, Displaced(move.id, move.origin, why)))

    def fail_head(
        self, rec: ArmRecord, code: RejectCode, reason: str, out: list[Action], now: float
    ) -> None:
        """End ``rec``'s waiting head command as failed (``code``, ``reason``); the arm stands
        where it is and its next command, if any, is planned from there."""
        if not rec.queue or rec.state == "BUSY":
            return
        head, _t = rec.queue.popleft()
        self._new_head(rec)
        if code == "deadlock":
            self.stats.deadlock_failures += 1
        out.append(Notify(rec.name, Failed(head.id, code, reason)))
        if not rec.queue and rec.state == "WAIT":
            self._set_state(rec, "queue_empty", out, now)

    def planned_move(self, rec: ArmRecord, q: FloatArray, origin: Origin, label: str) -> PtpMove:
        """A planner-made move of ``rec`` to configuration ``q`` (waiting position, step-aside).

        Sent the way the arm's controller moves along the modelled path: as a tool pose
        (``movePTPCartesianAbs``) to a ``linear`` arm, as joint angles to a ``joint`` arm;
        on release, a move whose sweep is a joint-space line (a waiting position on the way
        of a joint target) is sent as joint angles whatever the arm's path model.
        """
        rec.generated += 1
        cmd_id = f"{rec.name}:{origin}:{rec.generated}"
        arm = self.cell.arms[rec.index]
        if arm.path_model == "joint":
            return PtpMove(cmd_id, q=np.array(q, dtype=np.float64), origin=origin, label=label)
        return PtpMove(cmd_id, X_WT=arm.kin.fk(q), origin=origin, label=label)

    def events_for(self, actions: list[Action], arm: str) -> list[PlannerEvent]:
        """The events among ``actions`` addressed to ``arm`` (convenience for callers and tests)."""
        return [a.event for a in actions if isinstance(a, Notify) and a.arm == arm]


def _follow(cmd: PtpMove, sweep: PathSweep) -> PtpMove:
    """A planner-made move sent so that the controller moves along ``sweep``: a joint-space
    sweep (e.g. a waiting position on the way of a joint target) as joint angles, whatever the
    arm's path model; a tool-line sweep as the tool pose it ends in."""
    if sweep.model == "joint" and cmd.q is None:
        return PtpMove(cmd.id, q=sweep.q[-1].copy(), origin=cmd.origin, label=cmd.label)
    return cmd


def _same_q(a: FloatArray, b: FloatArray) -> bool:
    """True when two reports agree within :data:`FROZEN_EPS_RAD` (max-norm, rad)."""
    d = np.subtract(a, b)
    return float(np.abs(d, out=d).max()) <= FROZEN_EPS_RAD


_EYE3 = np.eye(3)
_ORTHO_TOL = 1e-6 + 1e-5 * _EYE3
"""``np.allclose``'s tolerance (atol 1e-6 + rtol 1e-5 of the identity) per entry."""


def _det3(R: FloatArray) -> float:
    """Determinant of a 3x3 matrix."""
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    return float(a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g))


def _locate(samples: FloatArray, q: FloatArray, start: int) -> tuple[int, float]:
    """Segment of the polyline ``samples`` (k, nq) nearest to ``q``, at or after ``start``.

    Returns ``(segment, distance)``; the distance is the max-norm (rad) from ``q`` to the
    nearest point of that segment.  A one-sample polyline is a point (segment 0).  The
    reference for :meth:`_Track.locate`, which gives the same results from per-sweep data.
    """
    if len(samples) == 1:
        return 0, float(np.max(np.abs(q - samples[0])))
    a = samples[start:-1]
    ab = samples[start + 1 :] - a
    den = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    t = np.minimum(np.maximum(np.einsum("ij,ij->i", q - a, ab) / den, 0.0), 1.0)
    p = a + t[:, None] * ab
    d = np.abs(p - q).max(axis=1)
    j = int(d.argmin())
    return start + j, float(d[j])


class _Track:
    """What locating reports on one running motion's sweep needs, computed once per sweep
    (:meth:`Planner._progress` runs on every report of a moving arm): the segments' joint
    steps (rad) and their squared lengths (rad²), and the elements the motion still needs
    from the segment the arm was last located in.  Same results as :func:`_locate` and
    :meth:`PathSweep.elements_from` (tested: ``tests/server/core/test_progress_track.py``)."""

    __slots__ = ("_ab", "_den", "_from", "_from_segment", "_seen", "sweep")

    def __init__(self, sweep: PathSweep) -> None:
        self.sweep = sweep
        q = sweep.q
        self._ab: FloatArray = q[1:] - q[:-1]
        self._den: FloatArray = np.maximum(np.einsum("ij,ij->i", self._ab, self._ab), 1e-18)
        self._from_segment = -1
        self._from: IntArray = intsets.EMPTY
        self._seen: tuple[bytes, int, tuple[int, float]] | None = None
        """(configuration, start, result) of the last :meth:`locate`: a held or standing arm
        reports the same configuration again and again."""

    def locate(self, q: FloatArray, start: int) -> tuple[int, float]:
        """:func:`_locate` of ``q`` (rad) on the sweep's samples from segment ``start``."""
        key = q.tobytes()
        seen = self._seen
        if seen is not None and seen[1] == start and seen[0] == key:
            return seen[2]
        samples = self.sweep.q
        if len(samples) == 1:
            return 0, float(np.max(np.abs(q - samples[0])))
        a = samples[start:-1]
        ab = self._ab[start:]
        t = np.einsum("ij,ij->i", q - a, ab)
        t /= self._den[start:]
        np.maximum(t, 0.0, out=t)
        np.minimum(t, 1.0, out=t)
        p = ab * t[:, None]
        p += a
        p -= q
        d = np.abs(p, out=p).max(axis=1)
        j = int(d.argmin())
        got = (start + j, float(d[j]))
        self._seen = (key, start, got)
        return got

    def elements_from(self, segment: int) -> IntArray:
        """:meth:`PathSweep.elements_from` ``(segment)`` (sorted flat indices), kept until the
        segment changes (read-only)."""
        if segment != self._from_segment:
            self._from = self.sweep.elements_from(segment)
            self._from.setflags(write=False)
            self._from_segment = segment
        return self._from
