"""Controllers that can be paused, resumed and stopped, and the lockstep simulator built on them,
for the wall-clock MLI server (:mod:`cospace.sim_backend.mli_server`).

:class:`~cospace.sim_backend.controller.EmulatedController` executes its FIFO queue to the end; a
real controller also obeys MCI's ``pause()``, ``resume()`` and ``stop()``.  Here:

- **pause**: after the controller's true hold latency the arm brakes along its path per its
  true stop data (:mod:`cospace.robots.stopping`: stop time and distance against speed) and
  rests there; the executing command and the queue wait; commands keep arriving.
- **resume**: the held motion re-accelerates along the rest of the same path at the rated rate
  and then follows its own profile; a command held before it moved (gripper, dwell, the
  controller's overhead) continues shifted by the length of the pause; queued commands follow.
- **stop**: every queued (and arriving) command is discarded; a moving arm brakes along its
  path to rest per the true stop data (with no stop data declared: within
  ``timing.accel_time_s``, the rated deceleration at full speed); a gripper action or a dwell
  ends at once.  The executing command and every
  discarded one are reported as :class:`~cospace.sim_backend.sim_events.Failed` (reason
  ``stopped``).

Time is discrete as in the base class: requests act at the last simulated sampling instant
``k * dt`` and take effect from the next one.  Units: m, rad, s.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import Gripper
from cospace.robots.cell import ArmConfig, CellConfig, TimingConfig
from cospace.robots.frames import DEG, MM
from cospace.robots.stopping import StopData, ramp_only
from cospace.sim_backend.controller import (
    MOTION_QUEUE_LIMIT,
    EmulatedController,
    PathDeviation,
    _Execution,
)
from cospace.sim_backend.ik import ArmKinematics
from cospace.sim_backend.lockstep import FeedbackFaults, LockstepSim
from cospace.sim_backend.scene import DEFAULT_DISTMAX
from cospace.sim_backend.sim_events import ControllerEvent, Done, Failed, Started

FloatArray = npt.NDArray[np.float64]

STOPPED_REASON = "stopped"
"""``Failed.reason`` of a command ended or discarded by :meth:`InterruptibleController.stop`."""


class InterruptibleController(EmulatedController):
    """An :class:`EmulatedController` that also obeys ``pause``, ``resume`` and ``stop``.

    Its stopping behaviour is its own *true* stop data (:attr:`true_stop`): the arm's
    ``emulated_stop`` table of the cell file if it has one, else what the arm declares
    (``stop``), else a ramp-only stop over ``timing.accel_time_s`` with no latency.  Setting the
    true data apart from the declared data is how a cell that declares less than its controller
    does is shown to fail.
    """

    def __init__(
        self,
        arm: ArmConfig,
        timing: TimingConfig,
        q_start: FloatArray | None = None,
        *,
        queue_limit: int = MOTION_QUEUE_LIMIT,
        kinematics: ArmKinematics | None = None,
        deviation: PathDeviation | None = None,
        true_stop: StopData | None = None,
    ) -> None:
        super().__init__(
            arm,
            timing,
            q_start,
            queue_limit=queue_limit,
            kinematics=kinematics,
            deviation=deviation,
        )
        self.joint_speed_limit: FloatArray | None = (
            None
            if self.description.max_joint_speed is None
            else np.asarray(self.description.max_joint_speed, dtype=np.float64)
        )
        """Joint speed limits (rad/s), the bound of a joint move's speed fraction."""
        self.true_stop: StopData = (
            true_stop or arm.emulated_stop or arm.stop or self._default_stop(arm, timing)
        )
        """How this emulated controller really stops (s; m or rad of path)."""
        self._brake_at_k: int | None = None
        """A requested pause: the last instant before braking starts (hold latency)."""
        self._reasons: set[str] = set()
        """Why the arm is held (braking, or at rest, with the queue held): ``pause`` (a
        request, after the latency), ``authority`` (about to pass its movement authority),
        ``expired`` (its authority expired unrenewed; latched until :meth:`resume`), ``halted``
        (:meth:`halt`, a fault injected)."""
        self._authority: dict[str, tuple[float, float]] = {}
        """Command id -> (limit as a path fraction, expiry in s of controller time)."""
        self._cum: tuple[_Execution, FloatArray] | None = None
        """(an execution, the cumulative path length along its samples): a cache."""
        self._path_total: dict[str, float] = {}
        """Command id -> the length of its whole path (m or rad), from its first execution."""
        self.max_overrun = 0.0
        """Largest distance (m or rad of path) the arm was ever seen past its authority."""
        self._frozen_at_k: int | None = None
        """Held while not moving along a path (before the motion starts, gripper, dwell, idle):
        the instant the hold began; the command's timing shifts by the hold on resume."""
        self._braking: tuple[_Execution, FloatArray] | None = None
        """Held while moving: the interrupted execution and the fractional index into its
        samples of each braking sample (the braking execution is :attr:`_current`)."""
        self._stopped: dict[str, bool] = {}
        """Ids of commands ended by ``stop`` -> the gripper state to restore when they end."""

    def _default_stop(self, arm: ArmConfig, timing: TimingConfig) -> StopData:
        linear = arm.path_model == "linear"
        limit = self.description.max_joint_speed
        full = (
            timing.max_speed_mm_s
            if linear or limit is None
            else float(np.linalg.norm(np.asarray(limit))) / DEG
        )
        return ramp_only(0.0, timing.accel_time_s, linear or limit is None, full)

    # --- state ------------------------------------------------------------------------------

    @property
    def _held(self) -> bool:
        return bool(self._reasons)

    @property
    def paused(self) -> bool:
        """True between :meth:`pause` and :meth:`resume` (braking included), and while held
        by its movement authority."""
        return self._held or self._brake_at_k is not None

    @property
    def hold_reasons(self) -> frozenset[str]:
        """Why the arm is held now (empty: it is not)."""
        return frozenset(self._reasons)

    @property
    def braking(self) -> bool:
        """True while a paused arm is still decelerating along its path."""
        if self._braking is None or self._current is None:
            return False
        return self.k < self._current.k_last

    @property
    def outstanding(self) -> int:
        """Commands held: executing, queued and on their way in."""
        return (self._current is not None) + len(self._queue) + len(self._inbox)

    @property
    def stopping(self) -> bool:
        """True while the arm decelerates after :meth:`stop`."""
        ex = self._current
        return ex is not None and ex.cmd.id in self._stopped

    # --- requests ---------------------------------------------------------------------------

    def pause(self) -> None:
        """Hold the arm and its queue (idempotent).  The arm goes on for the true hold latency,
        then brakes along its path per the true stop data and rests there; the command in
        execution and the queue wait; commands keep arriving."""
        if self._brake_at_k is not None or "pause" in self._reasons:
            return
        latency = math.ceil(self.true_stop.hold_latency_s / self.dt - 1e-9)
        self._brake_at_k = self.k + max(latency, 0)

    def resume(self) -> None:
        """Continue after :meth:`pause` (idempotent), and after an authority expired: a held
        motion re-accelerates at the rated rate along the rest of the same path, then follows
        its own profile to the end; a hold that had not yet taken effect is withdrawn.  An arm
        still at its authority limit stays held until the authority is extended."""
        self._brake_at_k = None
        self._drop("pause")
        self._drop("expired")

    def halt(self) -> None:
        """Fault injection: the arm brakes to rest by itself (true stop data, no latency) and
        does not go on — a controller fault, an operator's hold at the pendant.  Neither
        :meth:`resume` nor a new authority lifts it; :meth:`stop` ends its motion."""
        self._add("halted")

    def authorize(self, cmd_id: str, limit: float, expires: float) -> None:
        """Movement authority for command ``cmd_id``: the arm may not pass ``limit`` (path
        fraction 0..1 of that command, measured as the arm's stop data measures paths) and is
        held, latched, once ``expires`` (s, this controller's time) passes unrenewed.  A new
        authority for the same command replaces the old one (extension, renewal)."""
        self._authority[cmd_id] = (min(max(limit, 0.0), 1.0), expires)
        ex = self._current
        if "authority" in self._reasons and ex is not None:
            base = self._braking[0] if self._braking is not None else ex
            if base.cmd.id != cmd_id:
                return
            v = self._braking_speed()
            frac = (
                v / (self.timing.max_speed_mm_s * MM)
                if self.true_stop.distance_unit == "mm"
                else 1.0
            )
            # go on only if braking from the pace it has now would still end short of the limit
            if self._room(base, self._rest_index()) > self.true_stop.distance(frac) + v * self.dt:
                self._drop("authority")

    def _add(self, reason: str) -> None:
        was = self._held
        self._reasons.add(reason)
        if not was:
            self._engage_hold()

    def _drop(self, reason: str) -> None:
        if reason not in self._reasons:
            return
        self._reasons.discard(reason)
        if self._reasons:
            return
        if self._braking is not None:
            orig, xs = self._braking
            self._braking = None
            self._current = self._reaccelerate(orig, xs)
        elif self._frozen_at_k is not None:
            shift = self.k - self._frozen_at_k
            self._frozen_at_k = None
            if self._current is not None:
                self._postpone(self._current, shift)
        self._free_at = max(self._free_at, self.t)

    def _postpone(self, ex: _Execution, shift: int) -> None:
        """Move ``ex``'s whole timing ``shift`` instants later (a motion frozen before it
        moved, or put back unstarted, goes on from where it stood)."""
        ex.k_first += shift
        ex.k_last += shift
        ex.t_start += shift * self.dt
        ex.t_end += shift * self.dt

    def stop(self) -> list[Failed]:
        """Discard every queued and arriving command and bring the arm to rest.

        Returns the :class:`Failed` events of the discarded commands (at the last sampling
        instant); the executing command, if any, decelerates along its path per the true stop
        data and is reported ``Failed`` by :meth:`step` once the arm is at rest.  A paused arm
        that is already at rest stops in place; one still braking comes to rest on its braking
        path.  Either way it is no longer paused.
        """
        t = max(self.t, 0.0)
        failed = [Failed(self.name, cmd.id, t, STOPPED_REASON) for _, cmd in self._queue]
        failed += [Failed(self.name, cmd.id, t, STOPPED_REASON) for _, _, cmd in self._inbox]
        self._queue.clear()
        self._inbox.clear()
        self._brake_at_k = None
        in_place = self._frozen_at_k is not None
        already_braking = self._braking is not None
        self._reasons.clear()
        self._frozen_at_k = None
        self._braking = None
        ex = self._current
        if ex is None or ex.cmd.id in self._stopped:
            self._free_at = max(self._free_at, self.t)
            return failed
        self._stopped[ex.cmd.id] = self.gripper_closed
        if already_braking:
            return failed  # the braking execution is the way to rest
        samples = np.zeros((0, len(self.q))) if in_place else self._brake(ex)[0]
        self._current = self._continue(ex, samples)
        return failed

    # --- braking and re-acceleration ----------------------------------------------------------

    def _continue(self, ex: _Execution, samples: FloatArray) -> _Execution:
        """``ex``'s command going on with ``samples`` from the next instant."""
        k0 = self.k
        k_last = k0 + len(samples)
        return _Execution(
            cmd=ex.cmd,
            t_start=ex.t_start,
            t_end=(k_last + 1) * self.dt,
            k_first=k0 + 1,
            samples=samples,
            q_start=self.q,
            q_end=samples[-1] if len(samples) else self.q,
            k_last=k_last,
        )

    def _index(self, ex: _Execution) -> int | None:
        """Index into ``ex.samples`` of the last instant, or None if ``ex`` is not moving
        along a path now (a gripper, a dwell, the time before the motion starts, its end)."""
        j = self.k - ex.k_first
        if isinstance(ex.cmd, Gripper) or len(ex.samples) == 0 or j < 0:
            return None
        return min(j, len(ex.samples) - 1)

    def _path_length(self, samples: FloatArray) -> FloatArray:
        """Cumulative path length at each sample (m of tool path on a ``linear`` arm, rad of
        joint-space path on a ``joint`` one), the measure the stop data's distances use."""
        if len(samples) < 2:
            return np.zeros(len(samples))
        if self.true_stop.distance_unit == "mm":
            pts = np.array([self.kin.fk(q)[:3, 3] for q in samples])
        else:
            pts = samples
        steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        return np.concatenate(([0.0], np.cumsum(steps)))

    def speed_fraction(self, samples: FloatArray, cum: FloatArray, j: int) -> tuple[float, float]:
        """(path speed, fraction of the arm's speed bound) at sample ``j``: tool speed (m/s)
        against ``timing.max_speed_mm_s`` on a ``linear`` arm, joint-space speed (rad/s)
        against the joint speed limits (the fastest joint's share) on a ``joint`` one."""
        if len(samples) < 2:
            return 0.0, 0.0
        a, b = (j - 1, j) if j > 0 else (0, 1)
        v = float(cum[b] - cum[a]) / self.dt
        if self.true_stop.distance_unit == "mm":
            return v, v / (self.timing.max_speed_mm_s * MM)
        if self.joint_speed_limit is None:
            return v, 1.0
        dq = np.abs(samples[b] - samples[a]) / self.dt
        return v, float(np.max(dq / self.joint_speed_limit))

    def _brake(self, ex: _Execution, j0: int | None = None) -> tuple[FloatArray, FloatArray]:
        """Braking samples (rad, (n, nq)) from the last instant to rest along ``ex``'s path
        per the true stop data, and their fractional indices into ``ex.samples``.

        From path speed ``v`` (fraction ``f``) the arm stops in ``T = stop_time(f)`` covering
        ``D = distance(f)`` of path: its speed falls as ``v (1 - t/T)^p`` with
        ``p = v T / D - 1`` (``p = 1``, a linear ramp, when ``D = v T / 2``), so time and
        distance are both the true ones; a path that ends sooner ends the braking there.
        """
        nq = len(self.q)
        if j0 is None:
            j0 = self._index(ex)
        if j0 is None:
            return np.zeros((0, nq)), np.zeros(0)
        cum = self._cumulative(ex)
        v, frac = self.speed_fraction(ex.samples, cum, j0)
        T = self.true_stop.time(frac)
        D = self.true_stop.distance(frac)
        if v <= 0.0 or T <= 0.0 or D <= 0.0:
            return self._along(ex.samples, np.array([float(j0)]))
        n = max(1, math.ceil(T / self.dt - 1e-9))
        p = max(0.0, v * T / D - 1.0)
        t = np.minimum(np.arange(1, n + 1, dtype=np.float64) * self.dt, T)
        travelled = v * T / (p + 1.0) * (1.0 - (1.0 - t / T) ** (p + 1.0))
        x = np.interp(cum[j0] + travelled, cum, np.arange(len(cum), dtype=np.float64))
        return self._along(ex.samples, x)

    def _reaccelerate(self, orig: _Execution, xs: FloatArray) -> _Execution:
        """The rest of ``orig`` from where braking left it: the path speed rises at the rated
        acceleration (full speed in ``timing.accel_time_s``) until it meets the speed of
        ``orig``'s own profile at that point of the path, then follows that profile to the
        end (its deceleration included)."""
        br = self._current
        assert br is not None
        cum = self._cumulative(orig)
        grid = np.arange(len(cum), dtype=np.float64)
        j = min(max(self.k - br.k_first, 0), len(xs) - 1) if len(xs) else 0
        x0 = float(xs[j]) if len(xs) else float(min(max(self.k - orig.k_first, 0), len(cum) - 1))
        s = float(np.interp(x0, grid, cum))
        v = 0.0
        if len(xs) and j > 0 and self.k < br.k_last:
            v = float(np.interp(xs[j], grid, cum) - np.interp(xs[j - 1], grid, cum)) / self.dt
        end = float(cum[-1])
        v_orig = np.diff(cum) / self.dt
        if self.true_stop.distance_unit == "mm":
            v_full = self.timing.max_speed_mm_s * MM
        else:
            v_full = float(v_orig.max()) if len(v_orig) else 0.0
        accel = v_full / self.timing.accel_time_s
        travelled: list[float] = []
        while s < end - 1e-12 and len(v_orig):
            here = float(np.interp(s, cum[:-1], v_orig))
            v = min(v + accel * self.dt, max(here, accel * self.dt))
            s = min(s + v * self.dt, end)
            travelled.append(s)
        x = np.interp(np.asarray(travelled, dtype=np.float64), cum, grid)
        samples, _ = self._along(orig.samples, x)
        ex = self._continue(orig, samples)
        ex.q_end = orig.q_end
        ex.path_offset = orig.path_offset + float(np.interp(x0, grid, cum))
        return ex

    @staticmethod
    def _along(path: FloatArray, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``path`` (n, nq) interpolated at fractional indices ``x`` (clipped to its end; the
        indices past the end are dropped but one)."""
        last = len(path) - 1
        x = np.minimum(x, last)
        if last > 0 and len(x) and x[-1] >= last:
            x = x[: int(np.searchsorted(x, last, side="left")) + 1]
        lo = np.floor(x).astype(int)
        hi = np.minimum(lo + 1, last)
        w = (x - lo)[:, None]
        out: FloatArray = (1.0 - w) * path[lo] + w * path[hi]
        return out, x

    def _engage_hold(self) -> None:
        """The hold latency has passed: brake (if moving along a path) or freeze."""
        ex = self._current
        if ex is not None and self._index(ex) is not None and ex.cmd.id not in self._stopped:
            samples, xs = self._brake(ex)
            self._braking = (ex, xs)
            self._current = self._continue(ex, samples)
        else:
            self._frozen_at_k = self.k

    # --- the control cycle ------------------------------------------------------------------

    def step(self, k: int) -> list[ControllerEvent]:
        """As :meth:`EmulatedController.step`, but a held arm only brakes to rest (its command
        and queue wait), a movement authority is never passed, and a command ended by
        :meth:`stop` is reported :class:`Failed` instead of :class:`Done`."""
        if k <= self.k:
            raise ValueError(f"sampling instant {k} is not after the last one ({self.k})")
        events: list[ControllerEvent] = []
        if self._brake_at_k is not None and k > self._brake_at_k:
            if self._brake_at_k > self.k:
                events = self._step_plain(self._brake_at_k)
            self._brake_at_k = None
            self._add("pause")
        if not self._held:
            self._check_authority()
        if self._held:
            self._hold_step(k)
            return events
        return events + self._step_plain(k)

    # --- movement authority -----------------------------------------------------------------

    def _cumulative(self, ex: _Execution) -> FloatArray:
        """Cumulative path length along ``ex.samples`` (from its first sample)."""
        if self._cum is None or self._cum[0] is not ex:
            self._cum = (ex, self._path_length(ex.samples))
            if ex.path_offset == 0.0:
                self._path_total.setdefault(ex.cmd.id, float(self._cum[1][-1]))
        return self._cum[1]

    def _room(self, ex: _Execution, j: float) -> float:
        """Path (m or rad) between fractional sample ``j`` of ``ex`` and its authority limit
        (inf without one)."""
        auth = self._authority.get(ex.cmd.id)
        if auth is None or auth[0] >= 1.0 or len(ex.samples) < 2:
            return math.inf
        cum = self._cumulative(ex)
        here = float(np.interp(j, np.arange(len(cum), dtype=np.float64), cum))
        total = self._path_total.get(ex.cmd.id, float(cum[-1]))
        return auth[0] * total - (ex.path_offset + here)

    def _rest_index(self) -> float:
        """Fractional sample index of the interrupted motion where the arm is now."""
        if self._braking is not None and self._current is not None:
            _, xs = self._braking
            br = self._current
            j = min(max(self.k - br.k_first, 0), len(xs) - 1) if len(xs) else 0
            return float(xs[j]) if len(xs) else 0.0
        ex = self._current
        if ex is not None and self._frozen_at_k is not None:
            j = self._frozen_at_k - ex.k_first  # held before it moved: where it froze
            return float(min(max(j, 0), max(len(ex.samples) - 1, 0)))
        at = None if ex is None else self._index(ex)
        return 0.0 if at is None else float(at)

    def _braking_speed(self) -> float:
        """Path speed (m/s or rad/s) of an arm still braking, else 0."""
        if self._braking is None or self._current is None or self.k >= self._current.k_last:
            return 0.0
        orig, xs = self._braking
        j = self.k - self._current.k_first
        if j < 1 or j >= len(xs):
            return 0.0
        cum = self._cumulative(orig)
        grid = np.arange(len(cum), dtype=np.float64)
        return float(np.interp(xs[j], grid, cum) - np.interp(xs[j - 1], grid, cum)) / self.dt

    def _check_authority(self) -> None:
        """Before the next instant: brake now if braking one instant later could pass the
        authority limit (true stop data, no latency: the controller's own check); hold,
        latched, once the authority has expired."""
        ex = self._current
        if ex is None or isinstance(ex.cmd, Gripper) or ex.cmd.id in self._stopped:
            return
        auth = self._authority.get(ex.cmd.id)
        if auth is None:
            return
        if self.t >= auth[1]:
            self._add("expired")
            return
        if auth[0] >= 1.0 or len(ex.samples) < 2:
            return
        j = self._index(ex)
        if j is None and self.k - ex.k_first != -1:
            return  # not moving along its path, nor about to take its first sample
        nxt = 0 if j is None else min(j + 1, len(ex.samples) - 1)
        if self._must_stop_short_of(ex, nxt):
            self._add("authority")

    def _must_stop_short_of(self, ex: _Execution, j: int) -> bool:
        """True if taking sample ``j`` of ``ex`` would leave no more room to the authority limit
        than the true stop distance from the pace there: the arm must brake (or not start) now."""
        _, frac = self.speed_fraction(ex.samples, self._cumulative(ex), j)
        return self._room(ex, float(j)) <= self.true_stop.distance(frac) + 1e-12

    def authority_overrun(self) -> float:
        """How far (m or rad of path) the arm is past its authority limit now (<= 0: not)."""
        ex = self._braking[0] if self._braking is not None else self._current
        if ex is None:
            return -math.inf
        return -self._room(ex, self._rest_index())

    def stop_region(self) -> FloatArray:
        """Joint samples (rad, (n, nq)) of the path this arm would cover if a hold were issued
        now and took the true hold latency (or of the hold already under way), by its own plan
        and true stop data: where the ground truth checks it may still go."""
        ex = self._current
        if ex is None:
            return self.q[None, :].copy()
        if self._held:
            if self._braking is None:
                return self.q[None, :].copy()
            j = max(self.k - ex.k_first, 0)
            return ex.samples[min(j, len(ex.samples) - 1) :] if len(ex.samples) else self.q[None]
        j0 = self._index(ex)
        if j0 is None:
            return self.q[None, :].copy()
        if self._brake_at_k is not None:
            lat = max(self._brake_at_k - self.k, 0)
        else:
            lat = max(math.ceil(self.true_stop.hold_latency_s / self.dt - 1e-9), 0)
        jb = min(j0 + lat, len(ex.samples) - 1)
        braking, _ = self._brake(ex, jb)
        return np.concatenate((ex.samples[j0 : jb + 1], braking))

    def _check_started(self, events: list[ControllerEvent], k: int) -> None:
        """A motion that started within instant ``k`` (it came in, or the one before ended,
        since the last instant) is checked against its authority before its first sample, as
        :meth:`_check_authority` checks one about to take it: if it may not take it, it is put
        back at its start, unstarted, and frozen there (held by ``authority``).  Without this
        a motion whose authority arrived with it took a sample unchecked and then braked from
        that sample's pace, past a limit at its start."""
        ex = self._current
        if ex is None or isinstance(ex.cmd, Gripper) or len(ex.samples) < 2:
            return
        if ex.cmd.id in self._stopped or ex.cmd.id not in self._authority:
            return
        if not any(isinstance(ev, Started) and ev.cmd_id == ex.cmd.id for ev in events):
            return
        j = k - ex.k_first
        if j < 0:
            return  # not moving yet: the check before the next instant sees it
        if not self._must_stop_short_of(ex, 0):
            return
        self._postpone(ex, j + 1)
        self.q = ex.q_start
        self._add("authority")

    def _hold_step(self, k: int) -> None:
        """Instant ``k`` of a held arm: along its braking samples (if braking), else still."""
        self.k = k
        br = self._current
        if self._braking is not None and br is not None and len(br.samples):
            j = k - br.k_first
            if j >= 0:
                self.q = br.samples[min(j, len(br.samples) - 1)]
            self.max_overrun = max(self.max_overrun, self.authority_overrun())
        if "expired" not in self._reasons:
            ex = self._braking[0] if self._braking is not None else self._current
            auth = None if ex is None else self._authority.get(ex.cmd.id)
            if auth is not None and self.t >= auth[1]:
                self._reasons.add("expired")

    def _step_plain(self, k: int) -> list[ControllerEvent]:
        events = super().step(k)
        self._check_started(events, k)
        if self._current is not None and self._current.cmd.id in self._authority:
            self.max_overrun = max(self.max_overrun, self.authority_overrun())
        for ev in events:
            if isinstance(ev, Done | Failed):
                self._authority.pop(ev.cmd_id, None)
                self._path_total.pop(ev.cmd_id, None)
        if not self._stopped:
            return events
        out: list[ControllerEvent] = []
        for ev in events:
            if isinstance(ev, Done) and ev.cmd_id in self._stopped:
                self.gripper_closed = self._stopped.pop(ev.cmd_id)
                out.append(Failed(ev.arm, ev.cmd_id, ev.t, STOPPED_REASON))
            else:
                out.append(ev)
        return out


class RealtimeSim(LockstepSim):
    """A :class:`LockstepSim` whose controllers are :class:`InterruptibleController` s, with
    the ground truth's current contacts readable (:attr:`in_contact`).

    Arguments as :class:`LockstepSim`.
    """

    def __init__(
        self,
        cell: CellConfig,
        q_start: dict[str, FloatArray] | None = None,
        *,
        feedback_delay_s: float | None = None,
        faults: FeedbackFaults | None = None,
        distmax: float = DEFAULT_DISTMAX,
        queue_limit: int = MOTION_QUEUE_LIMIT,
        deviations: dict[str, PathDeviation] | None = None,
    ) -> None:
        super().__init__(
            cell,
            q_start,
            feedback_delay_s=feedback_delay_s,
            faults=faults,
            distmax=distmax,
            queue_limit=queue_limit,
            deviations=deviations,
        )
        self.arm_controllers: dict[str, InterruptibleController] = {
            a.name: InterruptibleController(
                a,
                cell.timing,
                self.controllers[a.name].q,
                queue_limit=queue_limit,
                kinematics=self.controllers[a.name].kin,
                deviation=self.deviations.get(a.name),
            )
            for a in cell.arms
        }
        """The controllers (the same objects as :attr:`controllers`), by arm."""
        self.controllers = {n: c for n, c in self.arm_controllers.items()}
        self._scene_q = {n: c.q for n, c in self.controllers.items()}

    @property
    def in_contact(self) -> frozenset[tuple[str, str]]:
        """Pairs of arms (in cell order) touching at the last simulated instant."""
        return frozenset(self._in_contact)
