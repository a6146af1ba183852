"""Closed-form IK of 6R arms with a spherical wrist and no shoulder offset (HP3J, UPJ, ...).

Such an arm has joint 1 turning the arm plane, joints 2 and 3 parallel (a planar two-link arm in
that plane) and joints 4-6 meeting in one point, the wrist centre.  The wrist centre position
fixes joints 1-3 (two choices of joint 1, two elbows), the remaining rotation fixes joints 4-6
(two wrist flips): up to eight solutions.  Everything is vectorised over poses, so the samples of
a whole path cost about as much as one damped-least-squares iteration each.

The geometry is read from the Pinocchio model at the zero configuration (joint origins and
axes in the base frame B, the tool placement) and checked; :meth:`SphericalWristIk.from_model`
returns None for an arm of another structure (the UR arms: offset wrist), which then uses the
damped-least-squares IK only.  Poses are in B (m, rad).  The solutions are exact to rounding
(tested against FK); which one a caller takes, and what it checks, is the caller's business
(:mod:`cospace.server.core.paths` takes the one nearest the previous path sample).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

GEOMETRY_TOL = 1e-9
"""Axes (rad) must satisfy the structure to this tolerance ..."""
POINT_TOL = 1e-7
"""... and points to this (m)."""
SINGULAR_TOL = 1e-10
"""Below this ``sin`` of joint 5 (or radius of the wrist centre about axis 1, m) a solution is
singular: the free joint keeps the seed's value."""
TWO_PI = 2.0 * math.pi


def _skew(a: FloatArray) -> FloatArray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _rot(axis: FloatArray, angle: FloatArray) -> FloatArray:
    """Rotations (..., 3, 3) about the unit ``axis`` (3,) by ``angle`` (...), rad (Rodrigues)."""
    K = _skew(axis)
    a = np.asarray(angle, dtype=np.float64)[..., None, None]
    return np.asarray(np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K), dtype=np.float64)


@dataclass(frozen=True)
class SphericalWristIk:
    """Closed-form IK (see module docstring).  Zero-configuration quantities in B (m)."""

    o1: FloatArray
    """A point of axis 1."""
    w: FloatArray
    """Joint axes (6, 3) at the zero configuration."""
    centre_in_tool: FloatArray
    """Wrist centre in the tool frame (constant)."""
    proj: FloatArray
    """Rows ``w1``, ``e0 = w2 x w1`` and ``w1 x e0`` (3, 3): coordinates about axis 1."""
    plane_offset: tuple[float, float]
    """``(o1 - o2)`` along ``w1`` and ``e0`` (m)."""
    A: complex
    """Link from joint 2 to joint 3 in the arm plane (``w1 + i e0`` coordinates, m)."""
    B: complex
    """Link from joint 3 to the wrist centre, same coordinates (m)."""
    sign3: float
    """``w3 = sign3 * w2``."""
    sign6: float
    """``w6 = sign6 * w4``."""
    tool_to_wrist: FloatArray
    """``R_tool0^T P`` (3, 3), P = columns ``w4, w5, w4 x w5``: the tool rotation into the wrist
    basis."""
    K1: FloatArray
    K1sq: FloatArray
    PtK2: FloatArray
    """``P^T [w2]x`` (3, 3)."""
    PtK2sq: FloatArray
    Pt: FloatArray
    q_lower: FloatArray
    q_upper: FloatArray

    @classmethod
    def from_model(cls, model: pin.Model, tool_frame_id: int) -> SphericalWristIk | None:
        """The solver of ``model`` (tool frame ``tool_frame_id``), or None if it does not fit."""
        if int(model.nq) != 6 or int(model.njoints) != 7:
            return None
        if [int(p) for p in model.parents] != [0, 0, 1, 2, 3, 4, 5]:
            return None
        data = model.createData()
        q0 = np.zeros(6)
        pin.forwardKinematics(model, data, q0)
        pin.updateFramePlacements(model, data)
        J = pin.computeJointJacobians(model, data, q0)
        o = np.array([data.oMi[j].translation for j in range(1, 7)])
        w = np.array(J[3:, :].T, dtype=np.float64)  # angular part of each column: the axes
        if not np.allclose(np.linalg.norm(w, axis=1), 1.0, atol=GEOMETRY_TOL):
            return None
        tol = GEOMETRY_TOL
        if abs(float(w[0] @ w[1])) > tol or np.linalg.norm(np.cross(w[1], w[2])) > tol:
            return None
        if abs(float(w[3] @ w[4])) > tol or abs(float(w[4] @ w[5])) > tol:
            return None
        if np.linalg.norm(np.cross(w[3], w[5])) > tol:
            return None
        # wrist centre: where axes 4 and 5 meet; axis 6 must pass through it too
        st, *_ = np.linalg.lstsq(np.stack([w[3], -w[4]], axis=1), o[4] - o[3], rcond=None)
        c = o[3] + st[0] * w[3]
        for j in (3, 4, 5):
            if np.linalg.norm(np.cross(c - o[j], w[j])) > POINT_TOL:
                return None
        # no lateral offset: axis 1, joints 2, 3 and the wrist centre in one plane normal to w2
        for p in (o[0], o[2], c):
            if abs(float((p - o[1]) @ w[1])) > POINT_TOL:
                return None
        oMt = data.oMf[tool_frame_id]
        R_t = np.array(oMt.rotation)
        p_t = np.array(oMt.translation)
        e0 = np.cross(w[1], w[0])
        proj = np.stack([w[0], e0, np.cross(w[0], e0)])
        a = o[2] - o[1]
        b = c - o[2]
        P = np.stack([w[3], w[4], np.cross(w[3], w[4])], axis=1)
        K2 = _skew(w[1])
        return cls(
            o1=o[0].copy(),
            w=w,
            centre_in_tool=R_t.T @ (c - p_t),
            proj=proj,
            plane_offset=(float((o[0] - o[1]) @ w[0]), float((o[0] - o[1]) @ e0)),
            A=complex(float(a @ w[0]), float(a @ e0)),
            B=complex(float(b @ w[0]), float(b @ e0)),
            sign3=float(np.sign(w[1] @ w[2])),
            sign6=float(np.sign(w[3] @ w[5])),
            tool_to_wrist=R_t.T @ P,
            K1=_skew(w[0]),
            K1sq=_skew(w[0]) @ _skew(w[0]),
            PtK2=P.T @ K2,
            PtK2sq=P.T @ K2 @ K2,
            Pt=P.T.copy(),
            q_lower=np.array(model.lowerPositionLimit, dtype=np.float64),
            q_upper=np.array(model.upperPositionLimit, dtype=np.float64),
        )

    def solutions(
        self, R: FloatArray, p: FloatArray, seed: FloatArray
    ) -> tuple[FloatArray, BoolArray]:
        """Every solution for tool poses ``R`` (k, 3, 3), ``p`` (k, 3) in B.

        ``seed`` (k, 6) only fills in the free joint of a singular solution (joint 1 with the
        wrist centre on axis 1, joint 4 with joint 5 at 0 or pi).  Returns ``(q, ok)``: ``q``
        (k, 8, 6) rad with every angle in (-pi, pi], ``ok`` (k, 8) whether that solution exists
        (the wrist centre is within reach for that choice of joint 1); joint limits are not
        applied.
        """
        k = len(p)
        Wc = p + R @ self.centre_in_tool  # wrist centre targets (k, 3)
        rw, re, rn = ((Wc - self.o1) @ self.proj.T).T
        q1a = np.arctan2(rn, re)
        rho = np.hypot(re, rn)
        sing1 = rho < SINGULAR_TOL
        if np.any(sing1):
            q1a = np.where(sing1, seed[:, 0], q1a)
        q1 = q1a[:, None] + np.array([0.0, math.pi])  # (k, 2)
        # planar coordinates (along w1, e0) of the wrist centre turned back by -q1, from joint 2
        Vr = (self.plane_offset[0] + rw)[:, None]
        Vi = self.plane_offset[1] + rho[:, None] * np.array([1.0, -1.0])  # (k, 2)
        A, B = self.A, self.B
        a2, b2 = abs(A), abs(B)
        kappa = (Vr * Vr + Vi * Vi - a2 * a2 - b2 * b2) / (2.0 * a2 * b2)
        reach = np.abs(kappa) <= 1.0 + 1e-12
        beta = math.atan2(B.imag, B.real) - math.atan2(A.imag, A.real)
        phi = np.arccos(np.clip(kappa, -1.0, 1.0))[:, :, None] * np.array([1.0, -1.0]) - beta
        cphi, sphi = np.cos(phi), np.sin(phi)
        ur = A.real + B.real * cphi - B.imag * sphi
        ui = A.imag + B.real * sphi + B.imag * cphi
        q2 = np.arctan2(Vi, Vr)[:, :, None] - np.arctan2(ui, ur)  # (k, 2, 2)
        q3 = self.sign3 * phi
        psi = q2 + phi  # joints 2 and 3 turn about parallel axes: one rotation about w2
        # the wrist's rotation in the basis P (w4, w5, w4 x w5):
        # M = P^T Rot(w2, -psi) Rot(w1, -q1) R R_tool0^T P = Rx(q4) Ry(q5) Rx(sign6 q6)
        G = R @ self.tool_to_wrist  # (k, 3, 3)
        s1 = np.sin(q1)[:, :, None, None]
        c1 = (1.0 - np.cos(q1))[:, :, None, None]
        H = G[:, None] - s1 * (self.K1 @ G)[:, None] + c1 * (self.K1sq @ G)[:, None]  # (k,2,3,3)
        sp = np.sin(psi)[..., None, None]
        cp = (1.0 - np.cos(psi))[..., None, None]
        L = self.Pt - sp * self.PtK2 + cp * self.PtK2sq  # (k, 2, 2, 3, 3)
        M = L @ H[:, :, None]
        m00, m01, m02 = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
        m10, m20 = M[..., 1, 0], M[..., 2, 0]
        s5 = np.hypot(m01, m02)
        q = np.empty((k, 2, 2, 2, 6))
        q[..., 0] = q1[:, :, None, None]
        q[..., 1] = q2[..., None]
        q[..., 2] = q3[..., None]
        q[..., 0, 4] = np.arctan2(s5, m00)
        q[..., 1, 4] = np.arctan2(-s5, m00)
        q[..., 0, 3] = np.arctan2(m10, -m20)
        q[..., 1, 3] = np.arctan2(-m10, m20)
        q[..., 0, 5] = np.arctan2(m01, m02)
        q[..., 1, 5] = np.arctan2(-m01, -m02)
        sing5 = s5 < SINGULAR_TOL
        if np.any(sing5):
            # joint 4 keeps the seed's value; Rx(gamma) = Ry(-q5) Rx(-q4) M
            for f in (0, 1):
                q4s = np.broadcast_to(seed[:, 3, None, None], s5.shape)
                q5 = q[..., f, 4]
                N = _rot(np.array([0.0, 1.0, 0.0]), -q5) @ _rot(np.array([1.0, 0.0, 0.0]), -q4s) @ M
                q[..., f, 3] = np.where(sing5, q4s, q[..., f, 3])
                q[..., f, 5] = np.where(sing5, np.arctan2(N[..., 2, 1], N[..., 1, 1]), q[..., f, 5])
        q[..., 5] *= self.sign6
        sol = q.reshape(k, 8, 6)
        sol -= TWO_PI * np.round(sol / TWO_PI)  # (-pi, pi]
        ok = np.broadcast_to(reach[:, :, None, None], (k, 2, 2, 2)).reshape(k, 8)
        return sol, ok

    def follow(
        self, R: FloatArray, p: FloatArray, q_start: FloatArray
    ) -> tuple[FloatArray, BoolArray]:
        """Solutions along poses ``R`` (k, 3, 3), ``p`` (k, 3) (B), each the one nearest (in
        joint space, whole turns folded) to the solution before it, the first nearest to
        ``q_start``.  Returns ``(q, ok)``: ``q`` (k, 6) continuous (no wrapping), ``ok`` (k,)
        whether that solution exists and lies inside the joint limits."""
        k = len(p)
        cand, exists = self.solutions(R, p, np.broadcast_to(q_start, (k, 6)))
        d0 = cand[0] - q_start
        d0 -= TWO_PI * np.round(d0 / TWO_PI)
        dist0 = np.where(exists[0], np.einsum("bj,bj->b", d0, d0), np.inf)
        b = int(np.argmin(dist0))
        # usually the same solution index all along: check that it is the nearest every time
        chain = cand[:, b]
        if k > 1:
            D = cand[1:] - chain[:-1, None, :]  # (k-1, 8, 6): from the chain to every solution
            D -= TWO_PI * np.round(D / TWO_PI)
            dist = np.where(exists[1:], np.einsum("kbj,kbj->kb", D, D), np.inf)
            if bool(np.all(np.argmin(dist, axis=1) == b)):
                steps_arr = np.concatenate([d0[b][None, :], D[:, b]])
                q = q_start + np.cumsum(steps_arr, axis=0)
                ok = exists[:, b] & np.all(
                    (q >= self.q_lower - 1e-9) & (q <= self.q_upper + 1e-9), axis=1
                )
                return q, ok
        choice = [b]
        steps = [d0[b]]
        if k > 1:
            D = cand[1:, None, :, :] - cand[:-1, :, None, :]  # (k-1, from, to, 6)
            D -= TWO_PI * np.round(D / TWO_PI)
            dist = np.where(exists[1:, None, :], np.einsum("kabj,kabj->kab", D, D), np.inf)
            nxt = np.argmin(dist, axis=2).tolist()  # (k-1, from): the nearest next solution
            for i in range(k - 1):
                b2 = nxt[i][b]
                steps.append(D[i, b, b2])
                choice.append(b2)
                b = b2
        q = q_start + np.cumsum(np.stack(steps), axis=0)
        idx = np.arange(k)
        ok = exists[idx, choice] & np.all(
            (q >= self.q_lower - 1e-9) & (q <= self.q_upper + 1e-9), axis=1
        )
        return q, ok
