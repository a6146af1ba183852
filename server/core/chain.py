"""Batched forward kinematics of a serial chain of revolute joints, in numpy.

Pinocchio computes one configuration per call (about 0.3 µs in C++), but reading its joint
placements back into numpy costs ~10 µs per configuration.  A path sweep needs the link
spheres of every sample at once, so :class:`SerialChain` evaluates ``k`` configurations in one
pass of array operations (product of joint transforms, ~9 array operations per joint whatever
``k``), with the constants read once from the Pinocchio model.  The same pass gives the
determinant of the 6x6 tool Jacobian (its sign tells the IK branch).

Frames: everything in the frame the chain is given at construction (the workspace W when
built with the arm's ``X_WB``).  Units: m, rad.  Only serial chains of 1-DoF revolute joints
are supported (every arm model of cospace); :meth:`SerialChain.from_model` returns None for
anything else and callers fall back to Pinocchio per configuration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin

FloatArray = npt.NDArray[np.float64]


def _skew(a: FloatArray) -> FloatArray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@dataclass(frozen=True)
class Placements:
    """Joint frames of ``k`` configurations as homogeneous matrices ``H`` (k, n + 1, 4, 4).

    Index 0 is the chain's root (the base placement); index ``j`` is joint ``j``'s frame.
    """

    H: FloatArray

    @property
    def R(self) -> FloatArray:
        """Rotations (k, n + 1, 3, 3)."""
        return self.H[..., :3, :3]

    @property
    def t(self) -> FloatArray:
        """Origins (k, n + 1, 3), m."""
        return self.H[..., :3, 3]


class SerialChain:
    """Forward kinematics of a serial revolute chain for many configurations at once.

    Args:
        placement_R / placement_t: per joint 1..n, the fixed placement of the joint frame in
            its parent's frame (n, 3, 3) and (n, 3), m.
        axes: per joint, its rotation axis in its own frame (n, 3), unit vectors.
        root: the pose (4x4) of the chain's root in the output frame (e.g. ``X_WB``).
    """

    def __init__(
        self, placement_R: FloatArray, placement_t: FloatArray, axes: FloatArray, root: FloatArray
    ) -> None:
        self.n = len(axes)
        self._p = np.asarray(placement_t, dtype=np.float64)
        # local rotation of joint j at angle q: Rp (I + sin q K + (1 - cos q) K²)
        self._A0 = np.asarray(placement_R, dtype=np.float64)
        self._A1 = np.stack([self._A0[j] @ _skew(axes[j]) for j in range(self.n)])
        self._A2 = np.stack([self._A1[j] @ _skew(axes[j]) for j in range(self.n)])
        self._axes = np.asarray(axes, dtype=np.float64)
        self.root = np.asarray(root, dtype=np.float64)

    @classmethod
    def from_model(cls, model: pin.Model, root: FloatArray) -> SerialChain | None:
        """The chain of ``model`` placed at ``root`` (4x4), or None if it is not a serial chain
        of revolute joints with one configuration variable each."""
        n = int(model.njoints) - 1
        if n < 1 or int(model.nq) != n or int(model.nv) != n:
            return None
        if [int(p) for p in model.parents] != [0, *range(n)]:
            return None
        if [int(model.joints[j].idx_q) for j in range(1, n + 1)] != list(range(n)):
            return None
        data = model.createData()
        R = np.empty((n, 3, 3))
        t = np.empty((n, 3))
        axes = np.empty((n, 3))
        q0 = pin.neutral(model)
        pin.forwardKinematics(model, data, q0)
        base = [pin.SE3(data.oMi[j]) for j in range(n + 1)]
        for j in range(1, n + 1):
            M = model.jointPlacements[j]
            R[j - 1] = M.rotation
            t[j - 1] = M.translation
            # the joint's axis: the relative rotation of its frame when it alone turns 1 rad
            q1 = q0.copy()
            q1[j - 1] += 1.0
            pin.forwardKinematics(model, data, q1)
            rel = base[j].rotation.T @ data.oMi[j].rotation
            w = np.asarray(pin.log3(rel), dtype=np.float64)
            if abs(float(np.linalg.norm(w)) - 1.0) > 1e-9:
                return None  # not a revolute joint turning 1 rad per unit
            translation = base[j].translation - data.oMi[j].translation
            if float(np.linalg.norm(translation)) > 1e-12:
                return None  # the joint origin moved: not a pure rotation about it
            axes[j - 1] = w
        return cls(R, t, axes, root)

    def local(self, j: int, q: FloatArray) -> FloatArray:
        """Frames (k, 4, 4) of joint ``j`` (0-based) in its parent's frame at angles ``q``
        (k,), rad."""
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        out = np.zeros((len(q), 4, 4))
        out[:, :3, :3] = (
            self._A0[j]
            + np.sin(q)[:, None, None] * self._A1[j]
            + (1.0 - np.cos(q))[:, None, None] * self._A2[j]
        )
        out[:, :3, 3] = self._p[j]
        out[:, 3, 3] = 1.0
        return out

    def placements(self, q: FloatArray) -> Placements:
        """Every joint frame (in the root's output frame) at configurations ``q`` (k, n), rad."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, self.n)
        k = len(q)
        local = np.empty((k, self.n, 4, 4))
        rot = local[:, :, :3, :3]
        np.multiply(np.sin(q)[:, :, None, None], self._A1, out=rot)
        rot += (1.0 - np.cos(q))[:, :, None, None] * self._A2
        rot += self._A0
        local[:, :, :3, 3] = self._p
        local[:, :, 3, :] = (0.0, 0.0, 0.0, 1.0)
        H = np.empty((k, self.n + 1, 4, 4))
        H[:, 0] = self.root
        for j in range(self.n):
            np.matmul(H[:, j], local[:, j], out=H[:, j + 1])
        return Placements(H)

    def points(
        self,
        pl: Placements,
        joint: npt.NDArray[np.int64],
        local: FloatArray,
        local_h: FloatArray | None = None,
    ) -> FloatArray:
        """Points (k, m, 3) fixed in joint frames: point ``i`` at ``local[i]`` (m, 3) in frame
        ``joint[i]`` (``local_h``: the same points with a fourth coordinate 1, (m, 4), when the
        caller keeps them)."""
        lh = (
            np.concatenate([local, np.ones((len(local), 1))], axis=1)
            if local_h is None
            else local_h
        )
        return np.asarray(np.einsum("kmij,mj->kmi", pl.H[:, joint, :3, :], lh), dtype=np.float64)

    def jacobian_det(self, pl: Placements, point: FloatArray) -> FloatArray:
        """``det`` (k,) of the 6 x n (n = 6) Jacobian of a frame at ``point`` (k, 3).

        Columns ``[w_j x (p - o_j); w_j]`` with ``w_j`` the joint axes and ``o_j`` their origins
        in the output frame; the frame's own orientation and the reference point change the
        Jacobian by a unimodular factor only, so this equals ``det`` of Pinocchio's ``LOCAL``
        tool Jacobian.
        """
        w = pl.R[:, 1:] @ self._axes[:, :, None]  # (k, n, 3, 1)
        w = w[..., 0]
        lever = point[:, None, :] - pl.t[:, 1:]
        J = np.empty((len(point), self.n, 6))  # transposed: one row per joint
        i1, i2 = [1, 2, 0], [2, 0, 1]
        np.subtract(w[..., i1] * lever[..., i2], w[..., i2] * lever[..., i1], out=J[..., :3])
        J[..., 3:] = w
        return np.asarray(np.linalg.det(J), dtype=np.float64)
