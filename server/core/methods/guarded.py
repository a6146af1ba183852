"""Method ``guarded``: enter space other arms are still leaving, under a movement authority.

Every other method releases a motion only when its *whole* sweep is free, so an entering arm
waits until the leaving arm has physically cleared all of the entering path.  ``guarded`` (the
second safety basis, ``docs/design.md`` "Guarded release") releases it earlier:

- **When.** The head motion's sweep is blocked only by arms that are *leaving* it: each is
  running a motion whose whole remaining sweep it holds (no authority of its own pending), and
  whose end pose (occupancy and standing shell there) misses the new sweep.  The leaving arm
  therefore never needs the entering arm's space, so neither can block the other mid-path;
  precedence goes by release order.  Otherwise the method is ``timed`` (waiting positions,
  step-asides and their whole-path reservations unchanged).
- **What it reserves.** Everything of the sweep that is free now; the rest (what leaving arms
  still hold) is taken over element by element as feedback frees it, never before.
- **The authority.** The arm may traverse the segments whose elements it all holds: the
  limit is the first sample of the first segment needing an element it does not hold.  The
  controller gets it (:class:`~cospace.server.core.actions.Authorize`: path fraction,
  configuration, expiry) and must bring the arm to rest before it; it is extended as elements
  are taken over and renewed before it expires.
- **The guard.** The planner's own channel: from the last report (the reported position
  projected on the path, :meth:`Guarded._reached`; its age), the
  arm's speed bound and the declared stop data (hold latency, stop distance at full speed), it
  issues :class:`~cospace.server.core.actions.Hold` at the latest tick after which a hold could
  no longer stop the arm before the limit, and :class:`~cospace.server.core.actions.Resume` once
  the limit has moved far enough ahead again.  A hold that outlasts ``timing.deadlock_fail_s``
  stops the motion (:class:`~cospace.server.core.actions.Stop`) and so fails its command, as an
  unresolved deadlock does: every accepted command ends.

Relies on (besides what method 2 relies on): the declared stop data bounding the true one
(hold latency, stop distance at any speed up to the bound), the speed bound, and the controller
honouring the authority or the hold.  Lengths: m of tool path (``linear``) or rad of joint path
(``joint``); times: s of planner time.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import ControllerCommand, PtpMove
from cospace.protocol.planner_events import Held, Resumed
from cospace.robots.description import load_robot
from cospace.robots.frames import MM
from cospace.robots.stopping import StopData
from cospace.server.core import intsets
from cospace.server.core.actions import Action, Authorize, Hold, Notify, Resume, Stop
from cospace.server.core.brake_check import BrakeCheck, BrakeProfile
from cospace.server.core.methods.base import Decision
from cospace.server.core.methods.timed import Timed
from cospace.server.core.paths import PathSweep
from cospace.server.core.reservations import FREE

if TYPE_CHECKING:
    from cospace.server.core.kinematics import ArmKinematics
    from cospace.server.core.planner import ArmRecord, Planner

IntArray = npt.NDArray[np.int64]

AUTHORITY_TTL_S = 1.0
"""Life (s) of a movement authority; the planner renews it at half of that.  Long enough that
a renewal is never late on a healthy planner (it ticks every 10 ms), short enough that a
stalled planner's arm is held within about a second."""
LATE_RENEWAL_S = 0.1
"""A renewal sent later than this before the last authority's expiry (s, planner time) may reach
the controller after it expired and latched a hold (a loaded daemon, a slow link): it is
followed by a ``resume``, which lifts that latch and nothing else — the new authority is in
force first, and the planner's own hold, if any, is not resumed."""
STRAY_TOLERANCE = 1e-3
"""How far (m of tool path, rad of joint path) a held arm's reported position may lie beyond its
stop bound before it counts as straying: the report's own resolution, not a safety margin."""
RESUME_HYSTERESIS_S = 0.02
"""A held arm is resumed only once the limit lies this much travel at full speed (s) beyond
where a hold would be needed again: no hold/resume chatter at every report.  Small, because a
resumed arm starts from rest and covers far less than the full-speed envelope the guard
assumes before the next report (measured on the eight ``bench apps`` scenarios with the guard
measuring from the end of the reported segment: mean Q 0.675 at 0.1 s, 0.703 at 0 s; 0.5 s
slower on each case run; holds per motion are counted, so chatter is visible)."""


def _limit_of(mine: npt.NDArray[np.bool_], sweep: PathSweep) -> int:
    """The last sample of ``sweep`` an arm holding the elements ``mine`` (a mask over
    ``sweep.elements``) may reach: the first segment needing one it does not hold (all held:
    the end)."""
    if mine.all():
        return sweep.segments
    return int(sweep.first_segment[~mine].min())


@dataclass
class _Authority:
    """A guarded arm's motion: its sweep, its limit and the guard's state."""

    cmd_id: str
    sweep: PathSweep
    limit: int
    """Samples ``0 .. limit`` may be reached; ``limit == sweep.segments``: the whole motion."""
    expires: float
    held: bool = False
    hold_since: float = 0.0
    stopped: bool = False
    """A Stop was sent: the hold lasted longer than ``timing.deadlock_fail_s``."""
    renewed: bool = False
    """An authority has been sent for this motion (the first one is no renewal)."""
    sent_at: float = 0.0
    """Planner time (s) the last authority for this motion was sent."""
    hold_bound: float = 0.0
    """Path position (m or rad) the arm may not pass after the last hold: where it was then
    plus the stop envelope the guard assumed (the declared stop profile)."""
    seen: tuple[float, float] | None = None
    """(time of the report, path position from it) of :meth:`Guarded._reached`'s last call."""
    recent: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=3))
    """(controller time s, path position) of the last stamped reports: the run-up a hold's
    :class:`~cospace.server.core.brake_check.BrakeCheck` starts from."""
    brake: BrakeCheck | None = None
    """The reports since the last hold against the declared braking (None: not held, or the
    arm's reports carry no controller time)."""

    @property
    def complete(self) -> bool:
        return self.limit >= self.sweep.segments


class _Line:
    """The straight line of a motion that :meth:`Guarded._reached` projects reports on: the
    tool line (m, W) of a ``linear`` sweep, the joint line (rad) of a ``joint`` one, from its
    first to its last sample; the projection of the last configuration asked about is kept
    (a held arm reports the same one again and again)."""

    __slots__ = ("_seen", "d", "den", "joint", "origin", "sweep")

    def __init__(self, sweep: PathSweep) -> None:
        self.sweep = sweep
        self.joint = sweep.model == "joint"
        ends = sweep.q if self.joint else sweep.tool_xyz
        self.origin: npt.NDArray[np.float64] = ends[0]
        self.d: npt.NDArray[np.float64] = ends[-1] - ends[0]
        self.den = float(np.dot(self.d, self.d))
        """Squared length of the line (m² or rad²)."""
        self._seen: tuple[bytes, float] | None = None

    def fraction(self, q: npt.NDArray[np.float64], kin: ArmKinematics) -> float:
        """Where configuration ``q`` (rad) projects on the line, as a fraction of it (0 at
        the first sample, 1 at the last; ``den`` must be positive)."""
        key = q.tobytes()
        if self._seen is not None and self._seen[0] == key:
            return self._seen[1]
        x = q - self.origin if self.joint else kin.fk(q)[:3, 3] - self.origin
        u = float(np.dot(x, self.d)) / self.den
        self._seen = (key, u)
        return u


GAP_WINDOW_S = 10.0
"""How long (s, planner time) a gap between two guard evaluations longer than a tick period keeps
widening the guard's envelope (:class:`_Cadence`)."""


class _Cadence:
    """When the guard last ran and the longest gap between its runs over the last
    :data:`GAP_WINDOW_S` (s, planner time): the envelope's bound on the time until it runs again.

    The envelope counts on the guard running again within ``nominal`` (the planner's tick
    period).  A daemon whose loop stalled (a long admission, a loaded host) ran it later than
    that; the gap seen is then counted instead, for a while, so that a hold is decided as early
    as the daemon's measured cadence needs, not as its declared one allows."""

    def __init__(self, nominal: float) -> None:
        self.nominal = nominal
        self.last: float | None = None
        self._gaps: deque[tuple[float, float]] = deque()
        self.longest = 0.0
        """The longest gap (s) ever seen (for benches)."""
        self.late = 0
        """Evaluations that came later than ``nominal`` after the one before."""

    def evaluated(self, now: float) -> None:
        """The guard runs at ``now``."""
        if self.last is not None:
            gap = now - self.last
            if gap > self.nominal * (1.0 + 1e-6):  # a tick's own rounding is no gap
                # a monotonic queue: a gap no longer than a later one can never be the
                # window's longest again, so the front is always the longest (O(1) per run)
                while self._gaps and self._gaps[-1][1] <= gap:
                    self._gaps.pop()
                self._gaps.append((now, gap))
                self.late += 1
                self.longest = max(self.longest, gap)
        self.last = now

    def bound(self, now: float) -> float:
        """The time (s) within which the guard is counted on to run again."""
        while self._gaps and self._gaps[0][0] < now - GAP_WINDOW_S:
            self._gaps.popleft()
        if not self._gaps:
            return self.nominal
        return max(self.nominal, self._gaps[0][1])


@dataclass
class GuardStats:
    """Counters (benches): guarded releases, authority extensions, holds, resumes."""

    guarded_releases: int = 0
    extensions: int = 0
    holds: int = 0
    resumes: int = 0
    held_s: float = 0.0
    """Total time (s) arms spent held by the guard."""
    stops: int = 0
    """Motions stopped because their hold outlasted ``timing.deadlock_fail_s``."""
    strays: int = 0
    """Held arms stopped for straying from the declared stop profile (hold late or ignored,
    motion while held)."""
    late_renewals: int = 0
    """Renewals after which the controller may have latched an expiry hold — sent late
    (:data:`LATE_RENEWAL_S`), or with the arm reporting no motion since the authority before —
    each followed by a ``resume``."""
    late_evaluations: int = 0
    """Guard runs that came more than a tick period after the one before (a stalled loop)."""
    longest_gap_s: float = 0.0
    """The longest time (s) between two guard runs."""


class Guarded(Timed):
    """Method ``guarded`` (see the module docstring)."""

    name = "guarded"

    def __init__(self, horizon: int = 2, idle_grace_s: float = 0.1) -> None:
        super().__init__(horizon=horizon, idle_grace_s=idle_grace_s)
        self._auth: dict[int, _Authority] = {}
        self.guard_stats = GuardStats()
        self._cadence = _Cadence(0.0)
        self._full_stops: dict[int, tuple[StopData, float]] = {}
        self._lines: dict[int, _Line] = {}
        self._owners_seen: dict[int, tuple[_Authority, int, bool]] = {}
        """Per arm, (authority, ``table.generation``, draining) when :meth:`on_update` last
        looked at the owners of its sweep."""
        """Per arm, the line of its guarded motion that :meth:`_reached` projects reports on."""

    def attach(self, planner: Planner) -> None:
        """Refuses a cell whose arms do not all declare their stopping data."""
        missing = [
            f"arms.{i}.stop ({a.name})"
            for i, a in enumerate(planner.cell.config.arms)
            if a.stop is None
        ]
        if missing:
            raise ValueError(
                "method guarded needs every arm's declared stop data (hold latency, stop time "
                f"and distance against speed): missing {', '.join(missing)}"
            )
        super().attach(planner)
        self._cadence = _Cadence(planner.cell.config.network.tick_period_s)

    # ----------------------------------------------------------------- data of an arm
    def _stop(self, arm: int) -> StopData:
        data = self.planner.cell.config.arms[arm].stop
        if data is None:  # pragma: no cover - refused when the method is chosen
            raise RuntimeError(f"arm {self.planner.arms[arm].name} declares no stop data")
        return data

    def _path_length(self, sweep: PathSweep) -> float:
        """Length of ``sweep`` in the stop data's measure: m of tool path or rad of joint path."""
        if sweep.model == "joint":
            return float(np.linalg.norm(sweep.q[-1] - sweep.q[0]))
        return sweep.length

    def _speed_bound(self, arm: int, sweep: PathSweep) -> float:
        """The arm's speed bound along ``sweep`` (m/s of tool path, or rad/s of joint path)."""
        if sweep.model == "joint":
            limits = load_robot(self.planner.cell.config.arms[arm].model).max_joint_speed
            if limits is None:
                return float("inf")
            return float(np.linalg.norm(np.asarray(limits)))
        return self.planner.timing.max_speed_mm_s * MM

    def _envelope(self, arm: int, sweep: PathSweep, age: float, now: float) -> float:
        """Path travel (same measure) an arm may still cover before it is at rest when a hold
        is decided now, on a report ``age`` s old: full speed through the age, until the guard
        runs again (a tick period, or the longest gap of late: :class:`_Cadence`) and the hold
        latency, then the stop distance from full speed."""
        stop = self._stop(arm)
        v = self._speed_bound(arm, sweep)
        return v * (age + self._cadence.bound(now) + stop.hold_latency_s) + self._full_stop(stop)

    def _full_stop(self, stop: StopData) -> float:
        """``stop.distance(1.0)``, the stop distance from full speed (m or rad), computed once
        per (frozen) declaration: the guard needs it on every report and tick."""
        got = self._full_stops.get(id(stop))
        if got is None or got[0] is not stop:
            got = self._full_stops[id(stop)] = (stop, stop.distance(1.0))
        return got[1]

    # ----------------------------------------------------------------- deciding
    def decide(
        self, rec: ArmRecord, head: PtpMove, sweep: PathSweep | None, now: float
    ) -> Decision:
        """Whole-path release if free; else a guarded release into space being left; else as
        ``timed`` (wait, or a waiting position)."""
        assert sweep is not None
        table = self.planner.table
        blocked = table.blocked_elements(rec.index, sweep.elements)
        if not np.any(blocked):
            return super().decide(rec, head, sweep, now)
        guarded = self._guarded(rec, sweep, blocked, now)
        if guarded is not None:
            return Decision(go=(head, sweep), reserve=guarded)
        return super().decide(rec, head, sweep, now)

    def _guarded(
        self, rec: ArmRecord, sweep: PathSweep, blocked: npt.NDArray[np.bool_], now: float
    ) -> IntArray | None:
        """The elements to reserve for a guarded release of ``sweep``, or None (also for an
        arm whose controller does not enforce movement authorities, or whose feedback age is
        not bounded — no round trip yet, a clock mismatch: whole-path only)."""
        if not rec.authorities or not math.isfinite(self.planner.feedback_age(rec, now)):
            return None
        p = self.planner
        owners = intsets.unique(p.table.owner[sweep.elements[blocked]])
        for b in owners:
            other = p.arms[int(b)]
            if not self._leaving(other, sweep):
                return None
        # no minimum free prefix: a motion whose limit is within its stop envelope is released
        # held (the hold goes with the release) and starts once the leaving arm has freed
        # enough; meanwhile its controller has accepted it and spends the command overhead
        return sweep.elements[~blocked]

    def _leaving(self, other: ArmRecord, sweep: PathSweep) -> bool:
        """True when ``other`` is leaving ``sweep``: it runs a motion whose whole remaining
        sweep it holds, and its end pose misses ``sweep``."""
        if other.state != "BUSY" or not isinstance(other.inflight, PtpMove):
            return False
        own = other.inflight_sweep
        if own is None:
            return False
        auth = self._auth.get(other.index)
        if auth is not None and not auth.complete:
            return False
        cell = self.planner.cell
        q_end = own.q[-1]
        end = intsets.union(
            cell.occupancy(other.index, q_end), cell.standing_shell(other.index, q_end)
        )
        return not intsets.intersects(end, sweep.elements)

    # ----------------------------------------------------------------- authority
    def _limit(self, arm: int, sweep: PathSweep) -> int:
        """The last sample ``arm`` may reach: the first segment needing an element it does not
        hold (all of them held: the end)."""
        return _limit_of(self.planner.table.owner[sweep.elements] == arm, sweep)

    def _authorize(self, rec: ArmRecord, auth: _Authority, now: float, out: list[Action]) -> None:
        # The controller may have latched an expiry hold when this renewal is late by the
        # planner's clock, or when the arm has reported no motion since the last authority was
        # sent: the planner cannot see when that one reached the controller (a loaded link or
        # daemon), and a latched arm stands still.  Either way a resume follows the new
        # authority; it lifts that latch and nothing else (an arm past or at its authority
        # stays held by its controller), never a hold of the guard's or of the application's.
        since_motion = rec.t_changed if rec.moved else rec.t_released
        reporting = rec.link_up and (not rec.stale or rec.frozen) and rec.fault is None
        still = reporting and since_motion <= auth.sent_at
        late = auth.renewed and (now >= auth.expires - LATE_RENEWAL_S or still)
        auth.renewed = True
        auth.sent_at = now
        auth.expires = now + AUTHORITY_TTL_S
        sw = auth.sweep
        out.append(
            Authorize(
                rec.name,
                auth.cmd_id,
                1.0 if auth.complete else float(sw.s[auth.limit]),
                tuple(float(v) for v in sw.q[auth.limit]),
                auth.expires,
            )
        )
        if late and not auth.held and not auth.stopped and not rec.paused:
            self.guard_stats.late_renewals += 1
            out.append(Resume(rec.name))

    def on_release(
        self,
        rec: ArmRecord,
        cmd: ControllerCommand,
        sweep: PathSweep | None,
        now: float,
        out: list[Action],
    ) -> None:
        self._auth.pop(rec.index, None)
        if sweep is None or not isinstance(cmd, PtpMove):
            return
        limit = self._limit(rec.index, sweep)
        if limit >= sweep.segments:
            return  # a whole-path release: no authority needed
        auth = _Authority(cmd.id, sweep, limit, now)
        self._auth[rec.index] = auth
        self.guard_stats.guarded_releases += 1
        self._authorize(rec, auth, now, out)
        self._guard_arm(rec.index, auth, now, out)  # a hold, if needed, goes with the release

    def on_update(self, now: float, out: list[Action]) -> None:
        """Take over what leaving arms freed, extend authorities, renew them, guard."""
        p = self.planner
        for arm, auth in list(self._auth.items()):
            rec = p.arms[arm]
            if rec.inflight is None or rec.inflight.id != auth.cmd_id:
                self._auth.pop(arm, None)
                continue
            sw = auth.sweep
            seen = self._owners_seen.get(arm)
            if not auth.complete and (
                seen is None
                or seen[0] is not auth
                or seen[1] != p.table.generation
                or seen[2] != p.draining
            ):
                # one look at the owners serves both the takeover and the limit; with no owner
                # changed since the last look (nor draining), neither can have changed
                owner = p.table.owner[sw.elements]
                free = owner == FREE
                if not p.draining and free.any():
                    p.table.reserve(arm, sw.elements[free])
                    owner[free] = arm  # what the table now says of them
                limit = _limit_of(owner == arm, sw)
                self._owners_seen[arm] = (auth, p.table.generation, p.draining)
                if limit > auth.limit:
                    auth.limit = limit
                    self.guard_stats.extensions += 1
                    self._authorize(rec, auth, now, out)
                    continue
            if now >= auth.expires - 0.5 * AUTHORITY_TTL_S:
                self._authorize(rec, auth, now, out)
        self._guard(now, out)

    def on_tick(self, now: float, out: list[Action]) -> None:
        self._guard(now, out)

    def _guard(self, now: float, out: list[Action]) -> None:
        """Hold an arm whose worst-case stop would pass its limit at the next tick; resume a
        held one whose limit has moved far enough ahead."""
        self._cadence.evaluated(now)
        self.guard_stats.late_evaluations = self._cadence.late
        self.guard_stats.longest_gap_s = self._cadence.longest
        for arm, auth in self._auth.items():
            self._guard_arm(arm, auth, now, out)

    def _guard_arm(self, arm: int, auth: _Authority, now: float, out: list[Action]) -> None:
        p = self.planner
        rec = p.arms[arm]
        sw = auth.sweep
        if auth.complete:
            if auth.held:
                self._resume(rec, auth, now, out)
            return
        length = self._path_length(sw)
        age = p.feedback_age(rec, now)
        reached = self._reached(rec, auth, length)
        self._track(rec, auth)
        limit = float(sw.s[auth.limit]) * length
        worst = reached + self._envelope(arm, sw, age, now)
        if not auth.held and worst >= limit:
            auth.hold_bound = worst
            self._hold(rec, auth, now, f"entering space {self._holders(arm, sw)} still leaves", out)
        elif auth.held and not auth.stopped and self._strays(rec, auth, reached, now, out):
            return
        elif auth.held:
            margin = RESUME_HYSTERESIS_S * self._speed_bound(arm, sw)
            if worst + margin < limit:
                self._resume(rec, auth, now, out)
            elif not auth.stopped and now - auth.hold_since >= p.timing.deadlock_fail_s:
                # bounded waiting, as for a deadlock: the motion is stopped and its command
                # fails (the controller reports it); its reservation stays until it is seen
                # standing
                auth.stopped = True
                why = (
                    f"held {now - auth.hold_since:.1f} s (deadlock_fail_s) entering space "
                    f"{self._holders(arm, sw)} does not leave: motion stopped"
                )
                self.guard_stats.stops += 1
                out.append(Notify(rec.name, Held(rec.inflight_for, why)))
                out.append(Stop(rec.name, why))

    def _strays(
        self, rec: ArmRecord, auth: _Authority, reached: float, now: float, out: list[Action]
    ) -> bool:
        """Check a held arm's feedback against the declared stop profile; on a breach stop it
        (:class:`~cospace.server.core.actions.Stop`: its command fails) and return True.

        A breach: the reported position past :attr:`_Authority.hold_bound` (more than
        :data:`STRAY_TOLERANCE` beyond), or a report that changed after the arm must be at rest
        (the hold, plus the declared hold latency and longest stop time, plus the feedback delay
        and one feedback period): a hold late or ignored, or motion while held (pendant,
        external start).  Only the straying arm is stopped; the arms it would meet go on, as
        freezing them could leave them in its way."""
        p = self.planner
        stop = self._stop(rec.index)
        t = p.timing
        rest_by = (
            auth.hold_since
            + stop.hold_latency_s
            + max(stop.stop_time_s)
            + t.feedback_delay_s
            + t.feedback_period_s
        )
        why = None
        if auth.brake is not None and auth.brake.verdict is not None:
            why = auth.brake.verdict
        elif reached > auth.hold_bound + STRAY_TOLERANCE:
            why = (
                f"past its declared stop profile after a hold ({reached - auth.hold_bound:.4f} "
                "beyond where it had to stop)"
            )
        elif rec.moved and rec.t_changed > rest_by:
            why = f"still moving {rec.t_changed - auth.hold_since:.2f} s after a hold"
        if why is None:
            return False
        auth.stopped = True
        self.guard_stats.strays += 1
        why = f"{why}: motion stopped"
        out.append(Notify(rec.name, Held(rec.inflight_for, why)))
        out.append(Stop(rec.name, why))
        return True

    def _reached(self, rec: ArmRecord, auth: _Authority, length: float) -> float:
        """How far along its motion (m of tool path or rad of joint path) the arm was at its
        last report: the reported position projected on the path (the tool position on the tool
        line of a ``linear`` motion, the configuration on the joint line of a ``joint`` one),
        never less than the start of the segment the planner has located it in.  Cached per
        report, and the projection per configuration (:class:`_Line`)."""
        sw = auth.sweep
        q = rec.q_report
        if q is None or rec.t_feedback is None:
            return float(sw.s[min(rec.progress + 1, sw.segments)]) * length
        if auth.seen is not None and auth.seen[0] == rec.t_feedback:
            return max(auth.seen[1], float(sw.s[rec.progress]) * length)
        line = self._lines.get(rec.index)
        if line is None or line.sweep is not sw:
            line = self._lines[rec.index] = _Line(sw)
        if line.den <= 1e-18:
            return float(sw.s[min(rec.progress + 1, sw.segments)]) * length
        u = line.fraction(q, self.planner.cell.arms[rec.index].kin)
        auth.seen = (rec.t_feedback, u * length)
        return max(u * length, float(sw.s[rec.progress]) * length)

    def _track(self, rec: ArmRecord, auth: _Authority) -> None:
        """Feed the arm's newest stamped report (its position projected on the path, as
        :meth:`_reached` cached it) to the run-up and to the hold's brake check."""
        t = rec.t_report
        if t is None or auth.seen is None or auth.seen[0] != rec.t_feedback:
            return
        if auth.recent and auth.recent[-1][0] >= t:
            return
        auth.recent.append((t, auth.seen[1]))
        if auth.brake is not None:
            auth.brake.add(t, auth.seen[1])

    def _brake_check(self, rec: ArmRecord, auth: _Authority, now: float) -> BrakeCheck | None:
        """The check of the reports after a hold decided at planner time ``now``: braking
        must have begun by ``now`` plus the declared hold latency, on the controller's clock
        at the latest (the offset's lower bound); None when the arm's reports carry no
        controller time or the offset is not bounded."""
        if not rec.clocked or rec.t_report is None or not rec.clock.known:
            return None
        lo, _ = rec.clock.bounds(now)
        stop = self._stop(rec.index)
        sw = auth.sweep
        profile = BrakeProfile(stop, self._speed_bound(rec.index, sw), sw.model != "joint")
        jitter = max(rec.stamp_error, default=0.0)
        check = BrakeCheck(now + stop.hold_latency_s - lo, profile, jitter)
        for t, s in auth.recent:
            check.add(t, s)
        return check

    def _hold(
        self, rec: ArmRecord, auth: _Authority, now: float, why: str, out: list[Action]
    ) -> None:
        auth.held = True
        auth.hold_since = now
        auth.brake = self._brake_check(rec, auth, now)
        self.guard_stats.holds += 1
        out.append(Hold(rec.name, why))
        out.append(Notify(rec.name, Held(rec.inflight_for, why)))

    def _resume(self, rec: ArmRecord, auth: _Authority, now: float, out: list[Action]) -> None:
        auth.held = False
        auth.brake = None
        self.guard_stats.resumes += 1
        self.guard_stats.held_s += now - auth.hold_since
        out.append(Resume(rec.name))
        out.append(Notify(rec.name, Resumed(rec.inflight_for)))

    def _holders(self, arm: int, sweep: PathSweep) -> str:
        owner = self.planner.table.owner[sweep.elements]
        names = [
            self.planner.arms[int(b)].name for b in intsets.unique(owner) if b not in (FREE, arm)
        ]
        return ", ".join(names) or "another arm"

    def authority_of(self, arm: int) -> _Authority | None:
        """The movement authority arm number ``arm`` moves under now (None: none)."""
        return self._auth.get(arm)

    def holds(self, rec: ArmRecord, now: float) -> bool:
        auth = self._auth.get(rec.index)
        return auth is not None and not auth.complete

    def done_outside(self, rec: ArmRecord, now: float) -> str | None:
        """A ``done`` of a motion whose authority does not reach its end: the arm claims to
        stand at an end it was not authorised to reach (held short of it, or its limit short
        of it), or stands where its reservation does not cover it."""
        auth = self._auth.get(rec.index)
        if auth is None or rec.inflight is None or rec.inflight.id != auth.cmd_id:
            return None
        if not auth.complete:
            where = "while held short of the end" if auth.held else "past its movement authority"
            return f"motion reported done {where}"
        end = self.planner.cell.occupancy(rec.index, auth.sweep.q[-1])
        if not self.planner.table.contains(rec.index, end):
            return "motion reported done at an end pose outside its reservation"
        return None

    def on_done(self, rec: ArmRecord, cmd: ControllerCommand, now: float) -> None:
        self._end(rec, now)
        super().on_done(rec, cmd, now)

    def on_failed(self, rec: ArmRecord, now: float) -> None:
        self._end(rec, now)
        super().on_failed(rec, now)

    def _end(self, rec: ArmRecord, now: float) -> None:
        auth = self._auth.pop(rec.index, None)
        if auth is not None and auth.held:
            self.guard_stats.held_s += now - auth.hold_since
