"""Closed-form IK of the cell's 6R arms: two structures, up to eight solutions each.

- :class:`SphericalWristIk`: a spherical wrist and no shoulder offset (HP3J, UPJ, ...).  Joint
  1 turns the arm plane, joints 2 and 3 are parallel (a planar two-link arm in that plane) and
  joints 4-6 meet in one point, the wrist centre.  The wrist centre position fixes joints 1-3
  (two choices of joint 1, two elbows), the remaining rotation fixes joints 4-6 (two wrist
  flips).
- :class:`OffsetWristIk`: Universal Robots geometry (UR3, UR5, ...): joints 2-4 parallel,
  lateral offsets, joints 5 and 6 offset from joint 4 (Hawkins' solution; see the class).

Everything is vectorised over poses, so the samples of a whole path cost about as much as one
damped-least-squares iteration each.  The geometry is read from the Pinocchio model at the
zero configuration (joint origins and axes in the base frame B, the tool placement) and
checked; each ``from_model`` returns None for an arm of another structure, and
:func:`closed_form_ik` picks the one that fits (None: the arm uses the damped-least-squares IK
only).  Poses are in B (m, rad).  The solutions are exact to rounding (tested against FK);
which one a caller takes, and what it checks, is the caller's business
(:mod:`cospace.server.core.paths` takes the one nearest the previous path sample,
:func:`follow_nearest`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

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


def _zero_geometry(model: pin.Model) -> tuple[pin.Data, FloatArray, FloatArray] | None:
    """A serial 6R chain's joint origins ``o`` and unit axes ``w`` ((6, 3) each, in the base
    frame B, m) at the zero configuration, with its data there (frame placements updated); None
    for a model of another shape (not six revolute joints in one chain, or axes not unit)."""
    if int(model.nq) != 6 or int(model.njoints) != 7:
        return None
    if [int(p) for p in model.parents] != [0, 0, 1, 2, 3, 4, 5]:
        return None
    data = model.createData()
    q0 = np.zeros(6)
    pin.forwardKinematics(model, data, q0)
    pin.updateFramePlacements(model, data)
    J = pin.computeJointJacobians(model, data, q0)
    o = np.array([data.oMi[j].translation for j in range(1, 7)], dtype=np.float64)
    w = np.array(J[3:, :].T, dtype=np.float64)  # angular part of each column: the axes
    if not np.allclose(np.linalg.norm(w, axis=1), 1.0, atol=GEOMETRY_TOL):
        return None
    return data, o, w


def _skew(a: FloatArray) -> FloatArray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _rot(axis: FloatArray, angle: FloatArray) -> FloatArray:
    """Rotations (..., 3, 3) about the unit ``axis`` (3,) by ``angle`` (...), rad (Rodrigues)."""
    K = _skew(axis)
    a = np.asarray(angle, dtype=np.float64)[..., None, None]
    return np.asarray(np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K), dtype=np.float64)


def _two_link(
    Vr: FloatArray, Vi: FloatArray, A: complex, B: complex
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Planar two-link arm ``V = e^{i q2} (A + B e^{i phi})`` (complex plane coordinates, m):
    for targets ``Vr + i Vi`` (any shape S, broadcast together) the two elbows' ``q2`` and
    ``phi`` (S + (2,), rad) and whether the target is within reach (S + (2,))."""
    a2, b2 = abs(A), abs(B)
    kappa = (Vr * Vr + Vi * Vi - a2 * a2 - b2 * b2) / (2.0 * a2 * b2)
    reach = np.abs(kappa) <= 1.0 + 1e-12
    beta = math.atan2(B.imag, B.real) - math.atan2(A.imag, A.real)
    phi = np.arccos(np.clip(kappa, -1.0, 1.0))[..., None] * np.array([1.0, -1.0]) - beta
    cphi, sphi = np.cos(phi), np.sin(phi)
    ur = A.real + B.real * cphi - B.imag * sphi
    ui = A.imag + B.real * sphi + B.imag * cphi
    q2 = np.arctan2(Vi, Vr)[..., None] - np.arctan2(ui, ur)
    return q2, phi, np.repeat(reach[..., None], 2, axis=-1)  # (S, 2): as phi


def _on_candidates(q: FloatArray, picks: FloatArray) -> FloatArray:
    """``q`` (k, 6), rad, the running sum of folded steps, put back onto the picked solutions
    ``picks`` (k, 6) shifted by the whole turns the sum found: the same angles up to rounding,
    but a function of each sample's pose alone, not of the bits of the start the sum began
    from (so a cyclic program's end configuration, and with it the next move's start and its
    cached sweep, repeat exactly from its second round)."""
    turns = np.round((q - picks) / TWO_PI)
    return np.asarray(picks + TWO_PI * turns, dtype=np.float64)


def follow_nearest(
    cand: FloatArray,
    exists: BoolArray,
    q_start: FloatArray,
    q_lower: FloatArray,
    q_upper: FloatArray,
) -> tuple[FloatArray, BoolArray]:
    """Pick one of the candidate solutions ``cand`` (k, m, 6), rad, of k poses along a path:
    each the one nearest (joint space, whole turns folded) to the pick before it, the first
    nearest to ``q_start`` (6,).  ``exists`` (k, m) says which candidates exist.  Returns
    ``(q, ok)``: ``q`` (k, 6) continuous (each pick unwrapped by whole turns towards the one
    before it), ``ok`` (k,) whether the pick exists and lies inside ``q_lower`` .. ``q_upper``
    (rad)."""
    k = len(cand)
    d0 = cand[0] - q_start
    d0 -= TWO_PI * np.round(d0 / TWO_PI)
    dist0 = np.where(exists[0], np.einsum("bj,bj->b", d0, d0), np.inf)
    b = int(np.argmin(dist0))
    # usually the same solution index all along: check that it is the nearest every time
    chain = cand[:, b]
    if k > 1:
        D = cand[1:] - chain[:-1, None, :]  # (k-1, m, 6): from the chain to every solution
        D -= TWO_PI * np.round(D / TWO_PI)
        dist = np.where(exists[1:], np.einsum("kbj,kbj->kb", D, D), np.inf)
        if bool((np.argmin(dist, axis=1) == b).all()):
            steps_arr = np.concatenate([d0[b][None, :], D[:, b]])
            q = _on_candidates(q_start + np.cumsum(steps_arr, axis=0), chain)
            ok = exists[:, b] & ((q >= q_lower - 1e-9) & (q <= q_upper + 1e-9)).all(axis=1)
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
    idx = np.arange(k)
    q = _on_candidates(q_start + np.cumsum(np.stack(steps), axis=0), cand[idx, choice])
    ok = exists[idx, choice] & ((q >= q_lower - 1e-9) & (q <= q_upper + 1e-9)).all(axis=1)
    return q, ok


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
        zero = _zero_geometry(model)
        if zero is None:
            return None
        data, o, w = zero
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

        ``seed`` (k, 6) or (1, 6), rad, only fills in the free joint of a singular solution
        (joint 1 with the wrist centre on axis 1, joint 4 with joint 5 at 0 or pi).  Returns
        ``(q, ok)``: ``q`` (k, 8, 6) rad with every angle in (-pi, pi], ``ok`` (k, 8) whether
        that solution exists (the wrist centre is within reach for that choice of joint 1);
        joint limits are not applied.
        """
        k = len(p)
        Wc = p + R @ self.centre_in_tool  # wrist centre targets (k, 3)
        rw, re, rn = ((Wc - self.o1) @ self.proj.T).T
        q1a = np.arctan2(rn, re)
        rho = np.hypot(re, rn)
        sing1 = rho < SINGULAR_TOL
        if sing1.any():
            q1a = np.where(sing1, seed[:, 0], q1a)
        q1 = q1a[:, None] + np.array([0.0, math.pi])  # (k, 2)
        # planar coordinates (along w1, e0) of the wrist centre turned back by -q1, from joint 2
        Vr = (self.plane_offset[0] + rw)[:, None]
        Vi = self.plane_offset[1] + rho[:, None] * np.array([1.0, -1.0])  # (k, 2)
        q2, phi, reach2 = _two_link(Vr, Vi, self.A, self.B)  # (k, 2, 2)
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
        if sing5.any():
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
        ok = np.repeat(reach2, 2, axis=2).reshape(k, 8)  # (k, 2, 2) per wrist flip
        return sol, ok

    def follow(
        self, R: FloatArray, p: FloatArray, q_start: FloatArray
    ) -> tuple[FloatArray, BoolArray]:
        """Solutions along poses ``R`` (k, 3, 3), ``p`` (k, 3) (B), each the one nearest (in
        joint space, whole turns folded) to the solution before it, the first nearest to
        ``q_start``.  Returns ``(q, ok)``: ``q`` (k, 6) continuous (no wrapping), ``ok`` (k,)
        whether that solution exists and lies inside the joint limits."""
        cand, exists = self.solutions(R, p, q_start[None, :])
        return follow_nearest(cand, exists, q_start, self.q_lower, self.q_upper)


def _axes_intersection(
    o_a: FloatArray, w_a: FloatArray, o_b: FloatArray, w_b: FloatArray
) -> FloatArray | None:
    """The point (3,), m, where the line through ``o_a`` along unit ``w_a`` meets the line
    through ``o_b`` along unit ``w_b``, or None if they miss each other by more than
    :data:`POINT_TOL` (or are parallel)."""
    if np.linalg.norm(np.cross(w_a, w_b)) < 1e-6:
        return None
    st, *_ = np.linalg.lstsq(np.stack([w_a, -w_b], axis=1), o_b - o_a, rcond=None)
    c = o_a + st[0] * w_a
    for o, w in ((o_a, w_a), (o_b, w_b)):
        if np.linalg.norm(np.cross(c - o, w)) > POINT_TOL:
            return None
    return np.asarray(c, dtype=np.float64)


@dataclass(frozen=True)
class OffsetWristIk:
    """Closed-form IK of 6R arms of Universal Robots geometry (UR3, UR5, UR10, ...).

    Structure (checked at the zero configuration, Pinocchio model, base frame B): joint 1
    perpendicular to joint 2; joints 2, 3 and 4 parallel (a planar two-link arm and a wrist
    joint, all turning about one direction ``n``); joint 5 perpendicular to joint 4 and meeting
    it in a point ``c45``; joint 6 perpendicular to joint 5, meeting it in ``c56`` and parallel
    to joint 4.  Lateral offsets along ``n`` are free (the UR's shoulder and wrist offsets), as
    is the distance from ``c45`` to ``c56`` along joint 5 (the UR's d5).  The solution follows
    Hawkins, "Analytic inverse kinematics for the Universal Robots UR-5/UR-10 arms" (2013), in
    product-of-exponentials form, so no DH frames are needed:

    1. ``c56`` lies on joints 5 and 6, so its target ``Q56`` follows from the tool pose; joints
       2-4 keep its coordinate along ``n`` and joint 5 does not move it, so that coordinate,
       ``d``, fixes joint 1 (two solutions, shoulder left / right).
    2. With joint 1 known, the wrist rotation ``Rot(n, psi) Rot(w5, q5) Rot(w6, q6)`` (``psi``
       the sum of joints 2-4 about ``n``) is an Euler decomposition: two wrist flips.
    3. With ``psi`` known, ``c45 = Q56 - Rot(n, psi) (c56 - c45)`` in the arm plane is the end of
       the planar two-link arm of joints 2 and 3: two elbows; joint 4 is ``psi`` less the rest.

    Up to eight solutions; vectorised over poses.  Poses are in B (m, rad).  Singular cases
    take the free joint from the seed: joint 1 when ``Q56`` lies on axis 1 (only possible with
    ``d = 0``), ``psi`` (and so joint 4) when joint 5 is at 0 or pi (joints 4 and 6 aligned).
    """

    o1: FloatArray
    """A point of axis 1 (m)."""
    proj: FloatArray
    """Rows ``w1``, ``e0 = n x w1`` and ``n`` (3, 3): coordinates about axis 1 (``n = w2``)."""
    lateral: float
    """``d``: ``(c56 - o1)`` along ``n`` (m), the lateral offset of the wrist."""
    plane_offset: complex
    """``o1 - o2`` in the arm plane (``w1 + i e0`` coordinates, m)."""
    A: complex
    """Link from joint 2 to joint 3 in the arm plane (same coordinates, m)."""
    B: complex
    """Link from joint 3 to ``c45``, same coordinates (m)."""
    D: complex
    """``c56 - c45`` at the zero configuration, same coordinates (m)."""
    c56_in_tool: FloatArray
    """``c56`` in the tool frame (constant, m)."""
    sign3: float
    """``w3 = sign3 * w2``."""
    sign4: float
    """``w4 = sign4 * w2``."""
    sign6: float
    """``w6 = sign6 * w4``."""
    tool_to_wrist: FloatArray
    """``R_tool0^T P`` (3, 3), P = columns ``w4, w5, w4 x w5``."""
    K1: FloatArray
    """``[w1]x`` (3, 3)."""
    K1sq: FloatArray
    Pt: FloatArray
    """``P^T`` (3, 3)."""
    q_lower: FloatArray
    """Joint lower limits (6,), rad."""
    q_upper: FloatArray
    """Joint upper limits (6,), rad."""

    @classmethod
    def from_model(cls, model: pin.Model, tool_frame_id: int) -> OffsetWristIk | None:
        """The solver of ``model`` (tool frame ``tool_frame_id``), or None if it does not fit
        (another structure, e.g. a spherical wrist)."""
        zero = _zero_geometry(model)
        if zero is None:
            return None
        data, o, w = zero
        tol = GEOMETRY_TOL
        if abs(float(w[0] @ w[1])) > tol:
            return None
        for i, j in ((1, 2), (1, 3), (3, 5)):  # parallel pairs
            if np.linalg.norm(np.cross(w[i], w[j])) > tol:
                return None
        if abs(float(w[3] @ w[4])) > tol or abs(float(w[4] @ w[5])) > tol:
            return None
        c45 = _axes_intersection(o[3], w[3], o[4], w[4])
        c56 = _axes_intersection(o[4], w[4], o[5], w[5])
        if c45 is None or c56 is None:
            return None
        n = w[1]
        e0 = np.cross(n, w[0])
        proj = np.stack([w[0], e0, n])

        def planar(v: FloatArray) -> complex:
            return complex(float(v @ w[0]), float(v @ e0))

        oMt = data.oMf[tool_frame_id]
        R_t = np.array(oMt.rotation)
        p_t = np.array(oMt.translation)
        P = np.stack([w[3], w[4], np.cross(w[3], w[4])], axis=1)
        K1 = _skew(w[0])
        return cls(
            o1=o[0].copy(),
            proj=proj,
            lateral=float((c56 - o[0]) @ n),
            plane_offset=planar(o[0] - o[1]),
            A=planar(o[2] - o[1]),
            B=planar(c45 - o[2]),
            D=planar(c56 - c45),
            c56_in_tool=R_t.T @ (c56 - p_t),
            sign3=float(np.sign(n @ w[2])),
            sign4=float(np.sign(n @ w[3])),
            sign6=float(np.sign(w[3] @ w[5])),
            tool_to_wrist=R_t.T @ P,
            K1=K1,
            K1sq=K1 @ K1,
            Pt=P.T.copy(),
            q_lower=np.array(model.lowerPositionLimit, dtype=np.float64),
            q_upper=np.array(model.upperPositionLimit, dtype=np.float64),
        )

    def solutions(
        self, R: FloatArray, p: FloatArray, seed: FloatArray
    ) -> tuple[FloatArray, BoolArray]:
        """Every solution for tool poses ``R`` (k, 3, 3), ``p`` (k, 3) in B (m).

        ``seed`` (k, 6) or (1, 6), rad, only fills in the free joint of a singular solution (see the
        class docstring).  Returns ``(q, ok)``: ``q`` (k, 8, 6) rad with every angle in
        (-pi, pi], ordered (shoulder, wrist flip, elbow); ``ok`` (k, 8) whether that solution
        exists (``Q56`` outside the cylinder of radius ``|d|`` about axis 1, ``c45`` within
        reach of the two-link arm); joint limits are not applied.
        """
        k = len(p)
        Q56 = p + R @ self.c56_in_tool  # (k, 3)
        rw, re, rn = ((Q56 - self.o1) @ self.proj.T).T
        # joint 1: rn cos q1 - re sin q1 = d  <=>  rho sin(beta - q1) = d
        rho = np.hypot(re, rn)
        d = self.lateral
        reach1 = rho >= abs(d) * (1.0 - 1e-12)
        sing1 = rho < SINGULAR_TOL
        beta = np.arctan2(rn, re)
        delta = np.arcsin(np.clip(d / np.maximum(rho, SINGULAR_TOL), -1.0, 1.0))
        if sing1.any():
            beta = np.where(sing1, seed[:, 0] + delta, beta)
        q1 = np.stack([beta - delta, beta - math.pi + delta], axis=1)  # (k, 2)
        side = np.sqrt(np.maximum(rho * rho - d * d, 0.0))
        # Q56 turned back by -q1, in the arm plane: (rw, +-side) (e0 coordinate re cos + rn sin)
        Vi0 = side[:, None] * np.array([1.0, -1.0])  # (k, 2)
        # the wrist's rotation in the basis P (w4, w5, w4 x w5):
        # M = P^T Rot(w1, -q1) R R_tool0^T P = Rx(psi) Ry(q5) Rx(sign6 q6)
        G = R @ self.tool_to_wrist  # (k, 3, 3)
        s1 = np.sin(q1)[:, :, None, None]
        c1 = (1.0 - np.cos(q1))[:, :, None, None]
        H = G[:, None] - s1 * (self.K1 @ G)[:, None] + c1 * (self.K1sq @ G)[:, None]  # (k,2,3,3)
        M = self.Pt @ H
        m00, m01, m02 = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
        m10, m20 = M[..., 1, 0], M[..., 2, 0]
        s5 = np.hypot(m01, m02)  # (k, 2)
        q5 = np.stack([np.arctan2(s5, m00), np.arctan2(-s5, m00)], axis=2)  # (k, 2, 2)
        psi = np.stack([np.arctan2(m10, -m20), np.arctan2(-m10, m20)], axis=2)
        c6 = np.stack([np.arctan2(m01, m02), np.arctan2(-m01, -m02)], axis=2)
        sing5 = s5 < SINGULAR_TOL
        if sing5.any():
            # psi keeps the seed's value; Rx(c6) = Ry(-q5) Rx(-psi) M
            s4 = self.sign4
            seed_psi = s4 * (seed[:, 1] + self.sign3 * seed[:, 2]) + seed[:, 3]
            psi_s = np.broadcast_to(seed_psi[:, None, None], psi.shape)
            N = (
                _rot(np.array([0.0, 1.0, 0.0]), -q5)
                @ _rot(np.array([1.0, 0.0, 0.0]), -psi_s)
                @ M[:, :, None]
            )
            psi = np.where(sing5[..., None], psi_s, psi)
            c6 = np.where(sing5[..., None], np.arctan2(N[..., 2, 1], N[..., 1, 1]), c6)
        # c45 turned back by -q1, from joint 2, in the arm plane (complex w1 + i e0):
        # V = (o1 - o2) + (rw + i Vi0) - e^{i sign4 psi} D
        turn = self.sign4 * psi  # rotation of joints 2-4 about n = w2 (k, 2, 2)
        Dr, Di = self.D.real, self.D.imag
        ct, st = np.cos(turn), np.sin(turn)
        Vr = self.plane_offset.real + rw[:, None, None] - (Dr * ct - Di * st)
        Vi = self.plane_offset.imag + Vi0[:, :, None] - (Dr * st + Di * ct)
        q2, phi, reach2 = _two_link(Vr, Vi, self.A, self.B)  # (k, 2, 2, 2)
        q = np.empty((k, 2, 2, 2, 6))
        q[..., 0] = q1[:, :, None, None]
        q[..., 1] = q2
        q[..., 2] = self.sign3 * phi
        # joint 4: psi = sign4 (q2 + phi) + q4 (rotations about w4)
        q[..., 3] = psi[..., None] - self.sign4 * (q2 + phi)
        q[..., 4] = q5[..., None]
        q[..., 5] = self.sign6 * c6[..., None]
        sol = q.reshape(k, 8, 6)
        sol -= TWO_PI * np.round(sol / TWO_PI)  # (-pi, pi]
        ok = (reach1[:, None, None, None] & reach2).reshape(k, 8)
        return sol, ok

    def follow(
        self, R: FloatArray, p: FloatArray, q_start: FloatArray
    ) -> tuple[FloatArray, BoolArray]:
        """As :meth:`SphericalWristIk.follow`: solutions along poses ``R`` (k, 3, 3), ``p``
        (k, 3) in B (m), each nearest the one before, the first nearest ``q_start`` (rad)."""
        cand, exists = self.solutions(R, p, q_start[None, :])
        return follow_nearest(cand, exists, q_start, self.q_lower, self.q_upper)


class ClosedFormIk(Protocol):
    """What :class:`cospace.server.core.kinematics.ArmKinematics` needs of a closed-form IK:
    poses ``R`` (k, 3, 3), ``p`` (k, 3) in the base frame B (m), joint vectors in rad."""

    @property
    def q_lower(self) -> FloatArray:
        """Joint lower limits (6,), rad."""
        ...

    @property
    def q_upper(self) -> FloatArray:
        """Joint upper limits (6,), rad."""
        ...

    def solutions(
        self, R: FloatArray, p: FloatArray, seed: FloatArray
    ) -> tuple[FloatArray, BoolArray]:
        """Every solution ``(q, ok)``: ``q`` (k, m, 6) in (-pi, pi], ``ok`` (k, m)."""
        ...

    def follow(
        self, R: FloatArray, p: FloatArray, q_start: FloatArray
    ) -> tuple[FloatArray, BoolArray]:
        """Solutions along a path, each nearest the one before (:func:`follow_nearest`)."""
        ...


def closed_form_ik(model: pin.Model, tool_frame_id: int) -> ClosedFormIk | None:
    """The closed-form IK that fits ``model`` (tool frame ``tool_frame_id``):
    :class:`SphericalWristIk` (HP3J, UPJ), :class:`OffsetWristIk` (UR), or None."""
    spherical = SphericalWristIk.from_model(model, tool_frame_id)
    if spherical is not None:
        return spherical
    return OffsetWristIk.from_model(model, tool_frame_id)
