"""Controllers that can be paused, resumed and stopped, and the lockstep simulator built on them,
for the wall-clock MLI server (:mod:`cospace.sim_backend.mli_server`).

:class:`~cospace.sim_backend.controller.EmulatedController` executes its FIFO queue to the end; a
real controller also obeys MCI's ``pause()``, ``resume()`` and ``stop()``.  Here:

- **pause**: the arm holds where it is at the last sampling instant (no deceleration ramp: an
  emulation), the executing command and the queue wait; commands keep arriving.
- **resume**: the executing command continues from where it was held, shifted in time by the
  length of the pause; queued commands follow.
- **stop**: every queued (and arriving) command is discarded; a moving arm decelerates along its
  path to rest within at most ``timing.accel_time_s`` (the controller's rated deceleration at
  full speed); a gripper action or a dwell ends at once.  The executing command and every
  discarded one are reported as :class:`~cospace.sim_backend.events.Failed` (reason ``stopped``).

Time is discrete as in the base class: requests act at the last simulated sampling instant
``k * dt`` and take effect from the next one.  Units: m, rad, s.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import Gripper
from cospace.robots.cell import ArmConfig, CellConfig, TimingConfig
from cospace.sim_backend.controller import (
    MOTION_QUEUE_LIMIT,
    EmulatedController,
    PathDeviation,
    _Execution,
)
from cospace.sim_backend.events import ControllerEvent, Done, Failed
from cospace.sim_backend.ik import ArmKinematics
from cospace.sim_backend.lockstep import FeedbackFaults, LockstepSim
from cospace.sim_backend.scene import DEFAULT_DISTMAX

FloatArray = npt.NDArray[np.float64]

STOPPED_REASON = "stopped"
"""``Failed.reason`` of a command ended or discarded by :meth:`InterruptibleController.stop`."""


class InterruptibleController(EmulatedController):
    """An :class:`EmulatedController` that also obeys ``pause``, ``resume`` and ``stop``."""

    def __init__(
        self,
        arm: ArmConfig,
        timing: TimingConfig,
        q_start: FloatArray | None = None,
        *,
        queue_limit: int = MOTION_QUEUE_LIMIT,
        kinematics: ArmKinematics | None = None,
        deviation: PathDeviation | None = None,
    ) -> None:
        super().__init__(
            arm,
            timing,
            q_start,
            queue_limit=queue_limit,
            kinematics=kinematics,
            deviation=deviation,
        )
        self._paused_at_k: int | None = None
        self._stopped: dict[str, bool] = {}
        """Ids of commands ended by ``stop`` -> the gripper state to restore when they end."""

    # --- state ------------------------------------------------------------------------------

    @property
    def paused(self) -> bool:
        """True between :meth:`pause` and :meth:`resume`."""
        return self._paused_at_k is not None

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
        """Hold the arm and its queue from the next sampling instant on (idempotent)."""
        if self._paused_at_k is None:
            self._paused_at_k = self.k

    def resume(self) -> None:
        """Continue after :meth:`pause`: the held command goes on where it was (idempotent)."""
        if self._paused_at_k is None:
            return
        shift = self.k - self._paused_at_k
        self._paused_at_k = None
        ex = self._current
        if ex is not None:
            dt_shift = shift * self.dt
            ex.k_first += shift
            ex.k_last += shift
            ex.t_start += dt_shift
            ex.t_end += dt_shift
        self._free_at = max(self._free_at, self.t)

    def stop(self) -> list[Failed]:
        """Discard every queued and arriving command and bring the arm to rest.

        Returns the :class:`Failed` events of the discarded commands (at the last sampling
        instant); the executing command, if any, decelerates and is reported ``Failed`` by
        :meth:`step` once the arm is at rest.  A paused arm is already at rest: it stops in
        place and is no longer paused.
        """
        t = max(self.t, 0.0)
        failed = [Failed(self.name, cmd.id, t, STOPPED_REASON) for _, cmd in self._queue]
        failed += [Failed(self.name, cmd.id, t, STOPPED_REASON) for _, _, cmd in self._inbox]
        self._queue.clear()
        self._inbox.clear()
        in_place = self._paused_at_k is not None
        self._paused_at_k = None
        ex = self._current
        if ex is None or ex.cmd.id in self._stopped:
            self._free_at = max(self._free_at, self.t)
            return failed
        self._stopped[ex.cmd.id] = self.gripper_closed
        samples = self._ramp(ex, in_place)
        k0 = self.k
        k_last = k0 + len(samples)
        self._current = _Execution(
            cmd=ex.cmd,
            t_start=ex.t_start,
            t_end=(k_last + 1) * self.dt,
            k_first=k0 + 1,
            samples=samples,
            q_start=self.q,
            q_end=samples[-1] if len(samples) else self.q,
            k_last=k_last,
        )
        return failed

    def _ramp(self, ex: _Execution, in_place: bool) -> FloatArray:
        """Samples (rad, shape (n, nq)) from the last instant to rest along ``ex``'s path.

        The path is re-timed with ``tau(s) = s - s**2 / (2 T)`` over ``T`` =
        ``timing.accel_time_s``: its speed falls linearly from what it was to zero, so at full
        speed the arm decelerates at the rated rate and never faster.
        """
        nq = len(self.q)
        j0 = self.k - ex.k_first
        if in_place or isinstance(ex.cmd, Gripper) or len(ex.samples) == 0 or j0 < 0:
            return np.zeros((0, nq))
        path = ex.samples[min(j0, len(ex.samples) - 1) :]
        T = self.timing.accel_time_s
        n = max(1, math.ceil(T / self.dt - 1e-9))
        s = np.arange(1, n + 1, dtype=np.float64) * self.dt
        tau = np.minimum(s, T)
        x = (tau - tau**2 / (2.0 * T)) / self.dt  # fractional index into ``path``
        last = len(path) - 1
        x = np.minimum(x, last)
        if last > 0:
            n_used = int(np.searchsorted(x, last, side="left")) + 1
            x = x[: min(n, n_used)]
        lo = np.floor(x).astype(int)
        hi = np.minimum(lo + 1, last)
        w = (x - lo)[:, None]
        out: FloatArray = (1.0 - w) * path[lo] + w * path[hi]
        return out

    # --- the control cycle ------------------------------------------------------------------

    def step(self, k: int) -> list[ControllerEvent]:
        """As :meth:`EmulatedController.step`, but nothing moves while paused, and a command
        ended by :meth:`stop` is reported :class:`Failed` instead of :class:`Done`."""
        if self._paused_at_k is not None:
            if k <= self.k:
                raise ValueError(f"sampling instant {k} is not after the last one ({self.k})")
            self.k = k
            return []
        events = super().step(k)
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
