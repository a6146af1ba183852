"""The emulated controller's kinematics for many configurations at once, in numpy.

A straight-line motion of the emulated controller needs an IK solution at every sampling
instant (300 for a 3 s move).  Solved one after the other through MuJoCo that is ~45 µs each,
almost all of it Python around ``mj_kinematics``.  :class:`BatchChain` evaluates the tool
site's pose and Jacobian of many configurations in one pass of array operations, from the same
MuJoCo model (body placements, hinge axes and anchors; the controller's own kinematics, not the
planner's Pinocchio model), and :func:`track_line` solves a whole sampled line with it: a few
samples one after the other through MuJoCo (the controller's own IK), the rest by damped Newton
steps on all of them at once from the straight joint-space interpolation of their neighbours.
Whatever does not converge, or looks like a branch change, is left to the caller's
sample-by-sample solve, so the batch changes the cost, not the outcome: every sample meets the
same tolerances.

Units: m, rad.  Frames: the arm's base frame B (the world of its own MuJoCo model).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)


def _quat_to_mat(quat: FloatArray) -> FloatArray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, dtype=np.float64))
    return out.reshape(3, 3)


def _skew(a: FloatArray) -> FloatArray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@dataclass(frozen=True)
class _Body:
    parent: int
    R: FloatArray
    p: FloatArray
    qadr: int
    """Position of the body's hinge angle in ``q``; -1 for a body without a joint."""
    K: FloatArray
    """Skew matrix of the hinge axis (body frame)."""
    anchor: FloatArray
    axis: FloatArray


class BatchChain:
    """Site pose and Jacobian of a tree of bodies with at most one hinge each (numpy).

    Only the bodies from the root to the site's body are evaluated.  A body rotation that is
    exactly the identity and a hinge anchor that is exactly zero are skipped rather than
    multiplied, and products of a stack of matrices with one fixed vector are one matrix-vector
    product over the stacked rows: each gives the same floating-point values as the plain
    per-configuration products (multiplying by exact ones and zeros adds nothing, and each row
    of a stacked product is the same dot product), so the result does not depend on these
    shortcuts.
    """

    def __init__(self, bodies: list[_Body], site_body: int, site_R: FloatArray, site_p: FloatArray):
        self.bodies = bodies
        self.site_body = site_body
        self.site_R = site_R
        self.site_p = site_p
        path: list[int] = []
        b = site_body
        while b > 0:
            path.append(b)
            b = bodies[b].parent
        self._path = path[::-1]
        """Bodies from the root's child to the site's body, each the parent of the next."""
        eye = np.eye(3)
        self._R_is_eye = [bool(np.array_equal(body.R, eye)) for body in bodies]
        self._anchor_is_zero = [not bool(np.any(body.anchor)) for body in bodies]
        self._KK = [body.K @ body.K for body in bodies]
        self._site_R_is_eye = bool(np.array_equal(site_R, eye))
        self._hinges = [i for i in self._path if bodies[i].qadr >= 0]
        """The bodies of :attr:`_path` with a hinge, in order."""
        self._hinge_qadr = np.array([bodies[i].qadr for i in self._hinges], dtype=np.int64)
        self._hinge_K = np.array([bodies[i].K for i in self._hinges]).reshape(-1, 3, 3)
        self._hinge_KK = np.array([self._KK[i] for i in self._hinges]).reshape(-1, 3, 3)

    @classmethod
    def from_model(cls, model: mujoco.MjModel, site_id: int) -> BatchChain | None:
        """The chain of ``model``'s site ``site_id``; None unless every joint is a hinge, at
        most one per body, with one ``qpos`` each."""
        if int(model.nq) != int(model.nv) or np.any(np.asarray(model.jnt_type) != _HINGE):
            return None
        joint_of: dict[int, int] = {}
        for j in range(int(model.njnt)):
            b = int(model.jnt_bodyid[j])
            if b in joint_of:
                return None
            joint_of[b] = j
        bodies = [_Body(-1, np.eye(3), np.zeros(3), -1, np.zeros((3, 3)), np.zeros(3), np.zeros(3))]
        for b in range(1, int(model.nbody)):
            jt = joint_of.get(b)
            axis = np.zeros(3) if jt is None else np.asarray(model.jnt_axis[jt], dtype=np.float64)
            bodies.append(
                _Body(
                    int(model.body_parentid[b]),
                    _quat_to_mat(model.body_quat[b]),
                    np.asarray(model.body_pos[b], dtype=np.float64).copy(),
                    -1 if jt is None else int(model.jnt_qposadr[jt]),
                    _skew(axis),
                    np.zeros(3) if jt is None else np.asarray(model.jnt_pos[jt], dtype=np.float64),
                    axis,
                )
            )
        return cls(
            bodies,
            int(model.site_bodyid[site_id]),
            _quat_to_mat(model.site_quat[site_id]),
            np.asarray(model.site_pos[site_id], dtype=np.float64).copy(),
        )

    def site(self, q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Site position (k, 3), rotation (k, 3, 3) and Jacobian (k, 6, nv) (rows 0-2 linear,
        3-5 angular, in B) at configurations ``q`` (k, nq)."""
        k = len(q)
        hinges = self._hinges
        ang = q[:, self._hinge_qadr, None, None]  # (k, h, 1, 1)
        # every hinge's rotation (k, h, 3, 3), I + sin K + (1 - cos) K^2, in one pass
        rots = _EYE3 + np.sin(ang) * self._hinge_K + (1.0 - np.cos(ang)) * self._hinge_KK
        # R, p: the current body's rotation (k, 3, 3) and origin (k, 3) in B; None stands for
        # the identity / the origin (the root's), exactly.
        R: FloatArray | None = None
        p: FloatArray | None = None
        axes = np.empty((k, len(hinges), 3))  # each hinge's axis in B
        anchors = np.empty((k, len(hinges), 3))  # and its anchor, in B
        h = 0
        for i in self._path:
            body = self.bodies[i]
            off = _rotate(R, body.p, k)
            p = off if p is None else p + off
            if not self._R_is_eye[i]:
                R = np.broadcast_to(body.R, (k, 3, 3)).copy() if R is None else R @ body.R
            if body.qadr >= 0:
                anchor_zero = self._anchor_is_zero[i]
                anchor = p if anchor_zero else p + _rotate(R, body.anchor, k)
                axes[:, h] = _rotate(R, body.axis, k)
                anchors[:, h] = anchor
                rot = rots[:, h]
                R = rot.copy() if R is None else R @ rot
                p = anchor if anchor_zero else anchor - _rotate(R, body.anchor, k)
                h += 1
        if R is None:
            R = np.broadcast_to(_EYE3, (k, 3, 3)).copy()
        Rs = R if self._site_R_is_eye else R @ self.site_R
        off = _rotate(R, self.site_p, k)
        ps = off if p is None else p + off
        J = np.zeros((k, 6, len(q[0])))
        r = ps[:, None, :] - anchors  # (k, h, 3)
        cols = self._hinge_qadr
        J[:, 0, cols] = axes[:, :, 1] * r[:, :, 2] - axes[:, :, 2] * r[:, :, 1]  # axis x r
        J[:, 1, cols] = axes[:, :, 2] * r[:, :, 0] - axes[:, :, 0] * r[:, :, 2]
        J[:, 2, cols] = axes[:, :, 0] * r[:, :, 1] - axes[:, :, 1] * r[:, :, 0]
        J[:, 3:, cols] = np.swapaxes(axes, 1, 2)
        return ps, Rs, J


_EYE3 = np.eye(3)


def _rotate(R: FloatArray | None, v: FloatArray, k: int) -> FloatArray:
    """``R @ v`` for a stack ``R`` (k, 3, 3) (None: the identity) and one vector ``v`` (3,):
    (k, 3), one matrix-vector product over the stacked rows."""
    if R is None:
        return np.broadcast_to(v, (k, 3)).copy()
    return (R.reshape(3 * k, 3) @ v).reshape(k, 3)


def rotation_errors(R_target: FloatArray, R: FloatArray) -> FloatArray | None:
    """Rotation vectors (k, 3) of ``R_target R^T`` (rad) when every angle is small (below
    ~2.6 deg, where ``vee`` of the skew part is the rotation vector to 1e-4 relative); None
    otherwise."""
    M = R_target @ np.swapaxes(R, -1, -2)
    tr = M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2]
    if not bool(np.all(tr > 2.998)):
        return None
    return 0.5 * np.stack(
        [M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1
    )


def newton_batch(
    chain: BatchChain,
    P: FloatArray,
    R: FloatArray,
    q: FloatArray,
    q_min: FloatArray,
    q_max: FloatArray,
    *,
    damping: float,
    max_step: float,
    accept: tuple[float, float],
    refine: tuple[float, float],
    max_iterations: int,
) -> tuple[FloatArray, FloatArray] | None:
    """Damped least squares on every pose (``P`` (k, 3), ``R`` (k, 3, 3), B) at once from
    ``q`` (k, nq), as the controller's IK iterates one pose: a start within the ``accept``
    tolerances (m, rad) is kept, else it iterates to the ``refine`` tolerances.  Returns the
    solutions and the site Jacobian (k, 6, nv) at each (:meth:`BatchChain.site`'s, from the
    iteration that accepted it), or None if any pose misses them within ``max_iterations``."""
    lam2 = damping * damping
    eye = np.eye(6)
    active = np.arange(len(q))
    q = q.copy()
    J_out = np.empty((len(q), 6, q.shape[1]))
    tol_p, tol_r = accept
    for _ in range(max_iterations + 1):
        p, Rq, J = chain.site(q[active])
        ep = P[active] - p
        er = rotation_errors(R[active], Rq)
        if er is None:
            return None
        done = (np.einsum("ij,ij->i", ep, ep) < tol_p * tol_p) & (
            np.einsum("ij,ij->i", er, er) < tol_r * tol_r
        )
        tol_p, tol_r = min(tol_p, refine[0]), min(tol_r, refine[1])
        J_out[active[done]] = J[done]
        if done.all():
            return q, J_out
        keep = ~done
        active, J = active[keep], J[keep]
        e = np.concatenate([ep[keep], er[keep]], axis=1)
        A = J @ np.swapaxes(J, 1, 2) + lam2 * eye
        dq = np.einsum("kji,kj->ki", J, np.linalg.solve(A, e[:, :, None])[:, :, 0])
        step = np.abs(dq).max(axis=1)
        big = step > max_step
        dq[big] *= (max_step / step[big])[:, None]
        q[active] = np.minimum(np.maximum(q[active] + dq, q_min), q_max)
    return None


def interpolate_between(q: FloatArray, solved: npt.NDArray[np.int64]) -> FloatArray:
    """Every row of ``q`` (n, nq) linearly interpolated between the rows ``solved`` (sorted,
    first 0, last n - 1), which are kept."""
    n = len(q)
    out = np.empty_like(q)
    idx = np.arange(n)
    for j in range(q.shape[1]):
        out[:, j] = np.interp(idx, solved, q[solved, j])
    return out


COARSE_STRIDE = 16
"""Samples solved one after the other (every COARSE_STRIDE-th) before the batch."""
MAX_BATCH_JUMP = 0.5
"""A joint step (rad) between neighbouring batch solutions larger than this is taken as a
branch change: the batch result is dropped."""
MIN_BATCH_DET = 5e-3
"""Lines with a sample whose ``|det J|`` (m, rad; ~1e-2 in normal work) is below this are
solved sample by sample: near a singularity the batch may track another joint path."""
MAX_BATCH_BEND = 1e-3
"""Largest second difference (rad) of the batch's joint samples; beyond it (a sharp bend the
predictor-seeded solve would not take) the batch result is dropped."""
