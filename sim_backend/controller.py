"""The emulated controller of one arm (middle + low level): FIFO motion queue, PTP path
generation, its own IK, joint angles every sampling period.

It stands in for a closed industrial controller and knows nothing of the planner.  Time is
discrete: the controller runs at sampling instants ``t_k = k * dt`` (``dt`` =
``timing.sampling_period_s``) and :meth:`EmulatedController.step` is called with ``k``.

Execution of one command (see :mod:`cospace.sim_backend.trajectory`):

- it starts when it has arrived and the previous command has ended (``t_start = max(arrival,
  previous end)``, exact, not rounded to a sampling instant, so back-to-back commands do not
  accumulate rounding), stands still for ``timing.command_overhead_s`` and then moves;
- :class:`~cospace.protocol.commands.PtpMove` to a tool pose ``X_WT``: along the arm's path model, a
  straight tool line (``path_model = "linear"``) tracked by IK at every sampling instant,
  or a straight line in joint space (``"joint"``) to the IK solution of the target;
- ``PtpMove`` to a joint target ``q``: always a straight line in joint space (as
  ``movePTPJointAbs`` does on industrial controllers), timed by the tool chord and the
  joint speed limits;
- :class:`~cospace.protocol.commands.Gripper` and :class:`~cospace.protocol.commands.Dwell`: stand
  still for the overhead plus ``duration``.

A *faulty* controller that does not follow the path the planner models can be emulated with a
:class:`PathDeviation`: Cartesian targets moved by joint interpolation although the arm's path
model is a straight tool line, and/or every Cartesian target reached with a constant position
error, for commands that start from a given time on (fault injection for verification).

The whole path of a move is computed when the move starts, so a move the controller cannot
execute (target out of reach or outside the joint limits, a straight line leaving the
workspace or crossing a singularity or a joint limit) is refused with a
:class:`~cospace.sim_backend.sim_events.Failed` before the arm moves, and the controller goes on
with its next queued command.  Nothing is raised mid-cycle.

Units: m, rad, s.  Frames: W (workspace), B (this arm's base, ``X_WB`` from the cell file).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import ControllerCommand, Dwell, Gripper
from cospace.robots.cell import ArmConfig, TimingConfig
from cospace.robots.description import load_robot
from cospace.sim_backend.batch_ik import (
    COARSE_STRIDE,
    MAX_BATCH_BEND,
    MAX_BATCH_JUMP,
    MIN_BATCH_DET,
    BatchChain,
    interpolate_between,
    newton_batch,
)
from cospace.sim_backend.ik import (
    DAMPING,
    MAX_STEP,
    REFINE_ORIENTATION_TOLERANCE,
    REFINE_POSITION_TOLERANCE,
    ArmKinematics,
)
from cospace.sim_backend.sim_events import ControllerEvent, Done, Failed, Started
from cospace.sim_backend.trajectory import (
    JointLine,
    ToolLine,
    TrapezoidProfile,
    motion_duration,
    path_parameter,
)

FloatArray = npt.NDArray[np.float64]

MOTION_QUEUE_LIMIT = 32
"""Commands a controller holds besides the one it executes; more are refused with Failed.
Industrial controllers buffer a handful of motion commands; 32 leaves the planner room."""
PATH_POSITION_TOLERANCE = 1e-6
"""Tool position error (m) an IK sample on a straight line may have (0.001 mm, far inside the
0.5 mm the tests allow); a sample that cannot get this close makes the line not trackable."""
PATH_ORIENTATION_TOLERANCE = 1e-4
"""Tool orientation error (rad) an IK sample on a straight line may have."""
TRACK_ITERATIONS = 20
"""IK iterations allowed per sampling instant while tracking a line (usually 0-2 are used)."""
TARGET_ITERATIONS = 300
"""IK iterations allowed for a target solved directly (joint-interpolated moves)."""
_EPS = 1e-9


@dataclass(frozen=True)
class PathDeviation:
    """How an emulated controller departs from the modelled path (an injected fault).

    - ``joint_interpolation``: a move to a tool pose is executed as a straight line in joint
      space to the IK solution of the target, even on a ``linear`` arm (a controller
      configured for ``MOVJ`` where the cell says ``MOVL``);
    - ``tool_offset_m``: every tool-pose target is reached displaced by this vector (m, in W)
      (a calibration / pose error); joint targets are not affected;
    - ``from_s``: only commands that start at or after this time (s) deviate.
    """

    joint_interpolation: bool = False
    tool_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    from_s: float = 0.0

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (*self.tool_offset_m, self.from_s)):
            raise ValueError("PathDeviation values must be finite")


@dataclass(eq=False)
class _Execution:
    """One command being executed: its timing and its precomputed samples."""

    cmd: ControllerCommand
    t_start: float
    t_end: float
    k_first: int
    """First sampling instant with a precomputed sample."""
    samples: FloatArray
    """q (rad) at instants ``k_first``, ``k_first + 1``, ... (shape (n, nq))."""
    q_start: FloatArray
    q_end: FloatArray
    k_last: int
    """Last sampling instant strictly before ``t_end``; the command is done after it."""
    path_offset: float = 0.0
    """Path length (m or rad) of the command covered before ``samples[0]``: non-zero for the
    rest of a motion resumed after a hold (:mod:`cospace.sim_backend.realtime`)."""


class PlanError(Exception):
    """A command this controller cannot execute (internal; reported as Failed)."""


class EmulatedController:
    """The controller of one arm: feed it commands with :meth:`receive`, clock it with
    :meth:`step`, read :attr:`q`.

    ``q_start`` (rad, shape (nq,)) is where the arm rests at the beginning; default the arm's
    ``home_q`` from the cell file, else all zero.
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
    ) -> None:
        self.arm = arm
        self.deviation = deviation
        """An injected departure from the modelled path (None: follows the model)."""
        self.name = arm.name
        self.timing = timing
        self.dt = timing.sampling_period_s
        self.description = load_robot(arm.model)
        self.kin = kinematics if kinematics is not None else ArmKinematics(self.description)
        self._batch_chain = BatchChain.from_model(self.kin.model, self.kin.site_id)
        self.X_WB: FloatArray = arm.X_WB
        self.X_BW: FloatArray = np.asarray(np.linalg.inv(self.X_WB), dtype=np.float64)
        if q_start is None:
            q_start = arm.home_q if arm.home_q is not None else np.zeros(self.kin.nq)
        q0 = np.array(q_start, dtype=np.float64)
        if q0.shape != (self.kin.nq,):
            raise ValueError(f"q_start for {arm.name!r} must have shape ({self.kin.nq},)")
        if not self.kin.within_limits(q0):
            raise ValueError(f"q_start for {arm.name!r} is outside the joint limits")
        self.q: FloatArray = q0
        """Joint angles (rad) at the last sampling instant."""
        self.k = -1
        """Last sampling instant stepped (-1 before the first)."""
        self.queue_limit = queue_limit
        self.gripper_closed = False
        self._inbox: list[tuple[float, int, ControllerCommand]] = []
        self._seq = 0
        self._queue: deque[tuple[float, ControllerCommand]] = deque()
        self._current: _Execution | None = None
        self._free_at = -math.inf

    # --- inputs -----------------------------------------------------------------------------

    def receive(self, cmd: ControllerCommand, t_arrival: float) -> None:
        """Deliver ``cmd`` at time ``t_arrival`` (s); it is taken in at the first sampling
        instant at or after that time."""
        self._inbox.append((t_arrival, self._seq, cmd))
        self._seq += 1
        self._inbox.sort(key=lambda e: (e[0], e[1]))

    # --- state ------------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Time (s) of the last sampling instant."""
        return self.k * self.dt

    @property
    def busy(self) -> bool:
        """True while a command is executing, queued or on its way in."""
        return self._current is not None or bool(self._queue) or bool(self._inbox)

    @property
    def queue_length(self) -> int:
        """Commands waiting in the motion queue (not counting the executing one)."""
        return len(self._queue)

    @property
    def planned_path(self) -> FloatArray | None:
        """Joint samples (n, nq), rad, of the command executing now, one per sampling instant
        from its first (read-only), or None when idle: what :attr:`q` will be, in advance."""
        if self._current is None:
            return None
        samples = self._current.samples
        samples.setflags(write=False)
        return samples

    @property
    def current_command(self) -> ControllerCommand | None:
        """The command executing now, if any."""
        return None if self._current is None else self._current.cmd

    def tool_pose(self) -> FloatArray:
        """Tool pose ``X_WT`` (4x4, m, in W) at the current ``q``."""
        return self.X_WB @ self.kin.fk(self.q)

    # --- the control cycle ------------------------------------------------------------------

    def step(self, k: int) -> list[ControllerEvent]:
        """Run the sampling instant ``k`` (time ``k * dt``): take in arrived commands, advance
        execution, set :attr:`q`.  Instants must increase; skipped ones are simply not sampled.
        """
        if k <= self.k:
            raise ValueError(f"sampling instant {k} is not after the last one ({self.k})")
        self.k = k
        t = k * self.dt
        events: list[ControllerEvent] = []
        while self._inbox and self._inbox[0][0] <= t + _EPS:
            arrival, _, cmd = self._inbox.pop(0)
            # An idle controller starts the first command at once: it takes one more.
            if len(self._queue) >= self.queue_limit + (self._current is None):
                events.append(
                    Failed(self.name, cmd.id, t, f"motion queue full ({self.queue_limit} commands)")
                )
            else:
                self._queue.append((arrival, cmd))
        while True:
            ex = self._current
            if ex is None:
                if not self._queue:
                    break
                arrival, cmd = self._queue.popleft()
                t_start = max(arrival, self._free_at)
                try:
                    ex = self._plan(cmd, t_start)
                except PlanError as err:
                    events.append(Failed(self.name, cmd.id, t, str(err)))
                    continue
                self._current = ex
                events.append(Started(self.name, cmd.id, t, t_start))
            if k > ex.k_last:
                self.q = ex.q_end
                self._free_at = ex.t_end
                self._current = None
                if isinstance(ex.cmd, Gripper):
                    self.gripper_closed = ex.cmd.close
                events.append(Done(self.name, ex.cmd.id, t))
                continue
            j = k - ex.k_first
            self.q = ex.q_start if j < 0 else ex.samples[j]
            break
        return events

    # --- planning ---------------------------------------------------------------------------

    def _ticks(self, t_from: float, t_end: float) -> tuple[int, int]:
        """Instants ``k`` with ``t_from < k dt < t_end`` as (first, last)."""
        k_first = math.floor(t_from / self.dt + _EPS) + 1
        k_last = math.ceil(t_end / self.dt - _EPS) - 1
        return k_first, k_last

    def _plan(self, cmd: ControllerCommand, t_start: float) -> _Execution:
        q0 = self.q
        t_motion = t_start + self.timing.command_overhead_s
        if isinstance(cmd, Gripper | Dwell):
            if cmd.duration < 0.0:
                raise PlanError(f"duration must be non-negative (got {cmd.duration} s)")
            t_end = t_motion + cmd.duration
            _, k_last = self._ticks(t_start, t_end)
            return _Execution(
                cmd, t_start, t_end, k_last + 1, np.zeros((0, len(q0))), q0, q0, k_last
            )
        if cmd.q is not None:
            q1 = self._check_joint_target(cmd.q)
            return self._plan_joint(cmd, t_start, t_motion, q1)
        assert cmd.X_WT is not None
        X_WT = np.asarray(cmd.X_WT, dtype=np.float64)
        if X_WT.shape != (4, 4) or not np.all(np.isfinite(X_WT)):
            raise PlanError("X_WT must be a finite 4x4 pose")
        dev = self.deviation
        joint = self.arm.path_model == "joint"
        if dev is not None and t_start >= dev.from_s - _EPS:
            X_WT = X_WT.copy()
            X_WT[:3, 3] += np.asarray(dev.tool_offset_m, dtype=np.float64)
            joint = joint or dev.joint_interpolation
        X_BT = self.X_BW @ X_WT
        if joint:
            return self._plan_joint(cmd, t_start, t_motion, self._solve_target(X_BT))
        return self._plan_line(cmd, t_start, t_motion, X_BT)

    def _check_joint_target(self, q: FloatArray) -> FloatArray:
        q1 = np.asarray(q, dtype=np.float64)
        if q1.shape != (self.kin.nq,):
            raise PlanError(f"joint target must have {self.kin.nq} values, got shape {q1.shape}")
        for j, name in enumerate(self.kin.joint_names):
            if not math.isfinite(q1[j]):
                raise PlanError(f"joint {name}: target is not a finite number")
            if q1[j] < self.kin.q_min[j] - _EPS or q1[j] > self.kin.q_max[j] + _EPS:
                raise PlanError(
                    f"joint {name}: target {math.degrees(q1[j]):.1f} deg is outside its range "
                    f"[{math.degrees(self.kin.q_min[j]):.1f}, "
                    f"{math.degrees(self.kin.q_max[j]):.1f}] deg"
                )
        return q1

    def _solve_target(self, X_BT: FloatArray) -> FloatArray:
        """IK of a target pose (in B), from the current q, then from the middle of the ranges."""
        mid = np.where(
            np.isfinite(self.kin.q_min + self.kin.q_max), (self.kin.q_min + self.kin.q_max) / 2, 0.0
        )
        best = None
        for seed in (self.q, mid):
            r = self.kin.solve(X_BT, seed, max_iterations=TARGET_ITERATIONS)
            if r.converged:
                return r.q
            if best is None or r.position_error < best.position_error:
                best = r
        assert best is not None
        raise PlanError(
            f"target unreachable: tool stays {best.position_error * 1000:.1f} mm, "
            f"{math.degrees(best.orientation_error):.1f} deg from it"
        )

    def _plan_joint(
        self, cmd: ControllerCommand, t_start: float, t_motion: float, q1: FloatArray
    ) -> _Execution:
        q0 = self.q
        line = JointLine(q0, q1)
        chord = float(np.linalg.norm(self.kin.fk(q1)[:3, 3] - self.kin.fk(q0)[:3, 3]))
        profile = line.profile(self.timing, chord, self.description.max_joint_speed)
        t_end = t_motion + motion_duration(profile)
        k_first, k_last = self._ticks(t_motion, t_end)
        u = [path_parameter(profile, k * self.dt - t_motion) for k in range(k_first, k_last + 1)]
        samples = q0 + np.asarray(u, dtype=np.float64)[:, None] * (q1 - q0)
        return _Execution(
            cmd, t_start, t_end, k_first, samples.reshape(-1, len(q0)), q0, q1, k_last
        )

    def _plan_line(
        self, cmd: ControllerCommand, t_start: float, t_motion: float, X_BT: FloatArray
    ) -> _Execution:
        q0 = self.q
        line = ToolLine(self.kin.fk(q0), X_BT)
        profile: TrapezoidProfile | None = line.profile(self.timing)
        t_end = t_motion + motion_duration(profile)
        k_first, k_last = self._ticks(t_motion, t_end)
        n = max(0, k_last - k_first + 1)
        samples = np.empty((n, len(q0)))
        t_rel = np.arange(k_first, k_first + n, dtype=np.float64) * self.dt - t_motion
        us = np.ones(n) if profile is None else profile.u_array(t_rel)
        P, R = line.poses(us)
        batch = self._track_batch(P, R, q0)
        if batch is not None:
            samples = batch
            n = 0  # nothing left to solve one by one
        q1 = q2 = q3 = q0  # q at the last three instants
        if batch is not None and len(batch):
            q1 = batch[-1]
        for j in range(n):
            # Seed: the previous instants' q extrapolated quadratically (a predictor that
            # mostly lands within the tolerance, so that instant needs no iteration).
            r = self.kin.solve_pR(
                P[j],
                R[j],
                3.0 * (q1 - q2) + q3,
                max_iterations=TRACK_ITERATIONS,
                position_tolerance=PATH_POSITION_TOLERANCE,
                orientation_tolerance=PATH_ORIENTATION_TOLERANCE,
            )
            u = float(us[j])
            if not r.converged:
                raise PlanError(self._line_failure(X_BT, u, r.position_error))
            samples[j] = r.q
            q1, q2, q3 = r.q, q1, q2
        r = self.kin.solve(X_BT, q1, max_iterations=TRACK_ITERATIONS)
        if not r.converged:
            raise PlanError(self._line_failure(X_BT, 1.0, r.position_error))
        return _Execution(cmd, t_start, t_end, k_first, samples, q0, r.q, k_last)

    def _track_batch(self, P: FloatArray, R: FloatArray, q0: FloatArray) -> FloatArray | None:
        """IK of a whole sampled line (positions ``P`` (n, 3), rotations ``R`` (n, 3, 3), in B)
        from ``q0``: every COARSE_STRIDE-th sample one after the other (as :meth:`_plan_line`
        does every sample), the others by batched Newton steps from the interpolation of their
        solved neighbours (:mod:`cospace.sim_backend.batch_ik`).  None, leaving the line to the
        sample-by-sample solve, when the line is short or any step does not converge or jumps.
        """
        n = len(P)
        chain = self._batch_chain
        if chain is None or n < 2 * COARSE_STRIDE:
            return None
        coarse = list(range(COARSE_STRIDE - 1, n, COARSE_STRIDE))
        if coarse[-1] != n - 1:
            coarse.append(n - 1)
        Q = np.empty((n + 1, len(q0)))  # row 0: the start, row i + 1: sample i
        Q[0] = q0
        q1 = q2 = q3 = q0
        for i in coarse:
            r = self.kin.solve_pR(
                P[i],
                R[i],
                3.0 * (q1 - q2) + q3,
                max_iterations=TRACK_ITERATIONS,
                position_tolerance=PATH_POSITION_TOLERANCE,
                orientation_tolerance=PATH_ORIENTATION_TOLERANCE,
            )
            if not r.converged:
                return None
            Q[i + 1] = r.q
            q1, q2, q3 = r.q, q1, q2
        solved = np.array([0, *(i + 1 for i in coarse)])
        guess = interpolate_between(Q, solved)
        unsolved = np.ones(n + 1, dtype=bool)
        unsolved[solved] = False
        rest = np.flatnonzero(unsolved)  # the other samples' rows, sorted
        got = newton_batch(
            chain,
            P[rest - 1],
            R[rest - 1],
            guess[rest],
            self.kin.q_min,
            self.kin.q_max,
            damping=DAMPING,
            max_step=MAX_STEP,
            accept=(PATH_POSITION_TOLERANCE, PATH_ORIENTATION_TOLERANCE),
            refine=(REFINE_POSITION_TOLERANCE, REFINE_ORIENTATION_TOLERANCE),
            max_iterations=TRACK_ITERATIONS,
        )
        if got is None:
            return None
        Q[rest], J_rest = got
        if float(np.abs(np.diff(Q, axis=0)).max()) > MAX_BATCH_JUMP:
            return None
        # Near a singularity many joint paths track the line within the tolerances and the
        # batch need not pick the one the sample-by-sample solve would: leave those lines to it
        # (seen on four_arms, verify seed 6: |det J| 1.4e-3, the batch's joints bending 60x
        # more sharply than the sequential solve's).  The batch's samples come with their
        # Jacobian; the ones solved one by one get theirs here.
        _, _, J_solved = chain.site(Q[solved[1:]])
        det_min = min(
            float(np.abs(np.linalg.det(J_rest)).min()),
            float(np.abs(np.linalg.det(J_solved)).min()),
        )
        if det_min < MIN_BATCH_DET:
            return None
        if n > 2 and float(np.abs(np.diff(Q, 2, axis=0)).max()) > MAX_BATCH_BEND:
            return None
        return Q[1:]

    def _line_failure(self, X_BT: FloatArray, u: float, error: float) -> str:
        try:
            self._solve_target(X_BT)
        except PlanError as err:
            return str(err)
        return (
            f"straight line not trackable: tool leaves the line by {error * 1000:.2f} mm at "
            f"{u * 100:.0f}% of the path (joint limit or singularity)"
        )
