"""The emulated controller's own inverse kinematics, on MuJoCo (a code path separate from the
planner's Pinocchio kinematics).

One :class:`ArmKinematics` per arm holds a MuJoCo model of that arm alone, rooted at its base
frame B, and a private ``MjData`` workspace.  Poses given to it are in B (``X_BT``); the
controller converts from W with the arm's ``X_WB``.

IK is damped least squares on the 6-D tool error (position in m, orientation as a rotation
vector in rad, both in B), with the joints clamped to their limits after every iteration.
Seeded by the previous sampling step's ``q``, it tracks a straight tool line continuously.

Units: m, rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

from cospace.robots.description import TOOL_FRAME, RobotDescription
from cospace.robots.linalg import raw_solve
from cospace.sim_backend.trajectory import rotation_log

FloatArray = npt.NDArray[np.float64]


_solve = raw_solve()

POSITION_TOLERANCE = 1e-6
"""IK converged when the tool position error is below this (m); far below the 0.5 mm a path
may deviate from its straight line."""
ORIENTATION_TOLERANCE = 1e-5
"""IK converged when the tool orientation error is below this (rad)."""
REFINE_POSITION_TOLERANCE = 1e-9
"""Once a seed needs iterating, iterate to this (m): Newton's quadratic convergence makes it
nearly free, and an exact sample makes the next instant's extrapolated seed good."""
REFINE_ORIENTATION_TOLERANCE = 1e-8
"""Orientation counterpart (rad) of :data:`REFINE_POSITION_TOLERANCE`."""
DAMPING = 1e-3
"""Damping λ of the least-squares step (m-equivalent); small, so steps are near Gauss-Newton
away from singularities and bounded near them."""
MAX_STEP = 0.2
"""Largest joint change (rad) per iteration, so that a far seed converges without jumping."""


@dataclass(frozen=True)
class IkResult:
    """Outcome of an IK solve: ``q`` (rad), whether it converged and the residual errors."""

    q: FloatArray
    converged: bool
    position_error: float
    """Tool position error (m) at ``q``."""
    orientation_error: float
    """Tool orientation error (rad) at ``q``."""
    iterations: int


class ArmKinematics:
    """MuJoCo kinematics of one arm in its base frame B: FK, Jacobian, damped-least-squares IK.

    ``model`` is immutable after construction; the ``MjData`` is this object's workspace, so an
    instance must not be shared between threads.
    """

    def __init__(self, description: RobotDescription) -> None:
        spec = description.build_mj_spec()
        spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        self.model: mujoco.MjModel = spec.compile()
        self.data: mujoco.MjData = mujoco.MjData(self.model)
        self.name = description.name
        self.nq: int = int(self.model.nq)
        self.site_id: int = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, TOOL_FRAME)
        if self.site_id < 0:
            raise ValueError(f"robot model {description.name!r} has no site {TOOL_FRAME!r}")
        limited = self.model.jnt_limited.astype(bool)
        rng = np.asarray(self.model.jnt_range, dtype=np.float64)
        self.q_min: FloatArray = np.where(limited, rng[:, 0], -np.inf)
        self.q_max: FloatArray = np.where(limited, rng[:, 1], np.inf)
        self.joint_names: tuple[str, ...] = tuple(
            str(self.model.joint(j).name) for j in range(self.model.njnt)
        )
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))
        self._J = np.zeros((6, self.model.nv))
        self._eye6 = np.eye(6)
        # views into the MjData buffers (fixed for the data's life): no attribute look-up
        # and array wrapper per IK iteration
        self._qpos: FloatArray = self.data.qpos
        self._site_xpos: FloatArray = self.data.site_xpos[self.site_id]
        self._site_xmat: FloatArray = self.data.site_xmat[self.site_id].reshape(3, 3)

    def _set(self, q: FloatArray) -> None:
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)

    def fk(self, q: FloatArray) -> FloatArray:
        """Tool pose ``X_BT`` (4x4, m) at configuration ``q`` (rad, shape (nq,))."""
        self._set(q)
        X = np.eye(4)
        X[:3, :3] = self.data.site_xmat[self.site_id].reshape(3, 3)
        X[:3, 3] = self.data.site_xpos[self.site_id]
        return X

    def jacobian(self, q: FloatArray) -> FloatArray:
        """Tool Jacobian (6, nv) at ``q``: rows 0-2 linear (m/rad), 3-5 angular, in B."""
        self._set(q)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site_id)
        return np.vstack([self._jacp, self._jacr])

    def within_limits(self, q: FloatArray, tol: float = 1e-9) -> bool:
        """True when every joint of ``q`` (rad) is inside its range."""
        return bool(np.all(q >= self.q_min - tol) and np.all(q <= self.q_max + tol))

    def solve(
        self,
        X_BT: FloatArray,
        q_seed: FloatArray,
        *,
        max_iterations: int = 100,
        damping: float = DAMPING,
        position_tolerance: float = POSITION_TOLERANCE,
        orientation_tolerance: float = ORIENTATION_TOLERANCE,
    ) -> IkResult:
        """Joint angles (rad) putting the tool at ``X_BT`` (4x4, m, in B), starting from ``q_seed``.

        Damped least squares with joint-limit clamping; returns the last iterate with
        ``converged = False`` when the tolerances (m, rad) are not met within
        ``max_iterations``.  A seed already within tolerance costs one forward kinematics.
        """
        return self.solve_pR(
            X_BT[:3, 3],
            X_BT[:3, :3],
            q_seed,
            max_iterations=max_iterations,
            damping=damping,
            position_tolerance=position_tolerance,
            orientation_tolerance=orientation_tolerance,
        )

    def solve_pR(
        self,
        p_target: FloatArray,
        R_target: FloatArray,
        q_seed: FloatArray,
        *,
        max_iterations: int = 100,
        damping: float = DAMPING,
        position_tolerance: float = POSITION_TOLERANCE,
        orientation_tolerance: float = ORIENTATION_TOLERANCE,
    ) -> IkResult:
        """:meth:`solve` for a target position ``p_target`` (3,) and rotation ``R_target``
        (3, 3), in B."""
        m, d, sid = self.model, self.data, self.site_id
        qpos, xpos, xmat = self._qpos, self._site_xpos, self._site_xmat
        J = self._J
        jacp, jacr = J[:3], J[3:]  # contiguous row blocks: MuJoCo writes J in place
        q_min, q_max = self.q_min, self.q_max
        q = np.minimum(np.maximum(np.asarray(q_seed, dtype=np.float64), q_min), q_max)
        lam2 = damping * damping
        damp = lam2 * self._eye6
        e = np.empty(6)
        e_p, e_r = e[:3], e[3:]
        ep = eo = math.inf
        it = 0
        for it in range(max_iterations + 1):
            qpos[:] = q
            mujoco.mj_kinematics(m, d)
            np.subtract(p_target, xpos, out=e_p)
            # the orientation error, as _rotation_error computes it, on Python floats
            M = R_target @ xmat.T
            m00, m01, m02, m10, m11, m12, m20, m21, m22 = M.ravel().tolist()
            if m00 + m11 + m22 > 2.998:
                e_r[:] = (0.5 * (m21 - m12), 0.5 * (m02 - m20), 0.5 * (m10 - m01))
            else:
                e_r[:] = rotation_log(M)
            ep = math.sqrt(float(e_p @ e_p))
            eo = math.sqrt(float(e_r @ e_r))
            if ep < position_tolerance and eo < orientation_tolerance:
                return IkResult(q, True, ep, eo, it)
            if it == 0:
                # The seed is not good enough: iterate to the tight tolerances, so that an
                # iterated solution is exact enough to extrapolate the next seed from.
                position_tolerance = min(position_tolerance, REFINE_POSITION_TOLERANCE)
                orientation_tolerance = min(orientation_tolerance, REFINE_ORIENTATION_TOLERANCE)
            if it == max_iterations:
                break
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jacp, jacr, sid)
            dq = J.T @ _solve(J @ J.T + damp, e)  # damped: never singular
            step = max(map(abs, dq.tolist()))
            if step > MAX_STEP:
                dq *= MAX_STEP / step
            q = np.minimum(np.maximum(q + dq, q_min), q_max)
        return IkResult(q, False, ep, eo, it)


_VEE = np.array([7, 2, 3])  # flat indices of (2, 1), (0, 2), (1, 0) in a 3x3 matrix


def _rotation_error(R_target: FloatArray, R: FloatArray) -> FloatArray:
    """Rotation vector (3,) of ``R_target R^T``, rad, in the frame of both: the orientation
    error.  Small angles (the tracking case) take the cheap ``vee`` of the skew part."""
    M = R_target @ R.T
    if M.trace() > 2.998:  # angle below ~2.6 deg: sin(angle) ~ angle to 1e-4 relative
        return np.asarray(0.5 * (M - M.T).take(_VEE), dtype=np.float64)
    return rotation_log(M)
