"""Path models of a PTP command and the elements their sweep occupies (§4.2.3).

A released PTP motion follows the path model of its arm's controller:

- ``linear``: the tool moves on a straight line in W with its orientation interpolated
  (slerp), the controller solving IK along it (paper §6);
- ``joint``: the joints move on a straight line in joint space.

The planner samples the path (tool step at most ``step`` m, 25 mm as in the paper), solves IK per
sample seeded by the previous one (so the branch never flips), and computes the elements each
*segment* between neighbouring samples can occupy: the spheres at both ends inflated by a bound on
how far any sphere centre strays between them (half the chord, plus margin, after subdividing
segments whose spheres move more than ``max_sphere_step``).  The union over segments therefore
contains the occupancy of every intermediate configuration, which the tests check against
brute-force 1 mm sampling.  A straight tool line whose samples lie on different IK branches
(opposite signs of ``det J``) crosses a singularity the controller cannot track: it is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from cospace.server.core.grid import VoxelGrid
from cospace.server.core.kinematics import ArmKinematics

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

PATH_STEP = 0.025
"""Tool step between samples (m): 25 mm, the paper's IK interval (§6)."""
ROTATION_STEP = math.radians(5.0)
"""Largest tool rotation between samples (rad)."""
MAX_SPHERE_STEP = 0.03
"""Segments where any link-sphere centre moves further (m) are subdivided."""
MAX_JOINT_STEP = 0.35
"""A joint jump larger than this (rad) between neighbouring samples is a branch flip or a
singularity: the path is refused rather than modelled wrongly."""
SWEEP_MARGIN = 0.0005
"""Added to the half-chord inflation (m) to cover curvature of a sphere's track in a segment."""
MAX_SUBDIVISION = 6
END_FRACTIONS = (1.0 / 16.0, 1.0 / 4.0)
"""Extra samples at these fractions of the first segment (and mirrored, of the last)."""
END_REFINE_CHORD = 0.004
"""End segments whose spheres move less than this (m) are not refined."""

SINGULAR_DET = 1e-9
"""``|det J|`` (6-joint arms; tool-frame Jacobian, m and rad) below which a sample is taken as
singular and belongs to no IK branch.  Zero configurations are exactly singular (0.0); typical
working configurations of the paper's arms are around 1e-2."""
LIMIT_WATCH = math.radians(2.0)
"""A segment with a joint sampled closer than this (rad) to its limit is checked between its
samples (:func:`_check_limits_between`): a line's joint curve can bend past a limit and back
between two 25 mm samples that both lie inside it, and the controller, which solves every
sampling period, then cannot follow the line (paper verify seeds 308, 2254, ...: 0.01 deg)."""
LIMIT_TOLERANCE = 1e-6
"""A joint may pass its limit by this much (rad, 0.00006 deg) on the solved line: far less than
the 1 µm of tool error the emulated controller's line tracking allows at any lever arm."""
LIMIT_SUBSAMPLES = 16
"""Sub-samples per watched segment (1.6 mm apart on a 25 mm segment)."""
TARGET_POSITION_TOL = 0.001
"""A ``q_target`` given with a linear target pose must put the tool within 1 mm of it ..."""
TARGET_ROTATION_TOL = math.radians(0.5)
"""... and within 0.5 deg of its orientation (IK itself solves to 10 µm / 0.1 mrad)."""


class PathError(ValueError):
    """A path that cannot be followed: an unreachable sample, a branch flip, a limit."""


@dataclass(frozen=True)
class PathSweep:
    """A sampled path and what it occupies.

    Attributes:
        q: joint samples (k, nq), rad; ``q[0]`` is the start, ``q[-1]`` the target.
        s: path parameter of each sample in [0, 1] (fraction of the tool line for ``linear``,
           of the joint line for ``joint``).
        tool_xyz: tool position (k, 3) in W, m.
        elements: flat indices of every element the whole motion may occupy (sorted).
        first_segment / last_segment: per entry of ``elements``, the first and last segment
           (0 .. k-2) whose sweep occupies it.
        length: tool path length, m.
        centres: link-sphere centres (k, n, 3) in W, m, of every sample, when the sweep was
           computed here (None for derived sweeps such as a prefix); the EWS check reuses them.
    """

    model: str
    q: FloatArray
    s: FloatArray
    tool_xyz: FloatArray
    elements: IntArray
    first_segment: IntArray
    last_segment: IntArray
    length: float
    segment_chord: FloatArray = field(repr=False)
    centres: FloatArray | None = field(default=None, repr=False, compare=False)

    @property
    def segments(self) -> int:
        """Number of segments (samples - 1)."""
        return len(self.q) - 1

    def elements_from(self, segment: int) -> IntArray:
        """Elements the motion still needs once the arm is in ``segment`` (or beyond)."""
        return self.elements[self.last_segment >= segment]

    def elements_until(self, segment: int) -> IntArray:
        """Elements the motion needs from the start through ``segment`` (inclusive)."""
        return self.elements[self.first_segment <= segment]


def _chords(centres: FloatArray) -> FloatArray:
    """Largest sphere-centre displacement (k-1,), m, between neighbouring samples (k, n, 3)."""
    d = centres[1:] - centres[:-1]
    return np.asarray(np.sqrt(np.einsum("kni,kni->kn", d, d).max(axis=1)), dtype=np.float64)


def _inflated_radius(radius: float, chord: float) -> float:
    inflate = 0.5 * chord * 1.1 + SWEEP_MARGIN
    return radius + math.ceil(inflate * 1e4) / 1e4  # quantised to 0.1 mm: bounded stencil cache


def _inflations(chord: FloatArray) -> FloatArray:
    """:func:`_inflated_radius` of radius 0 for every segment's ``chord`` (k-1,), m, in one
    pass: the same float operations elementwise, so the same values."""
    inflate = 0.5 * chord * 1.1 + SWEEP_MARGIN
    out: FloatArray = np.ceil(inflate * 1e4) / 1e4
    return out


def sweep_samples(
    kin: ArmKinematics,
    grid: VoxelGrid,
    q: FloatArray,
    s: FloatArray,
    model: str,
    length: float,
    centres: FloatArray | None = None,
    tool: FloatArray | None = None,
    chord: FloatArray | None = None,
) -> PathSweep:
    """Occupancy of the segments between the given joint samples (already dense enough).

    ``centres`` (k, n, 3) and ``tool`` (k, 3), W, m, are the samples' sphere centres and tool
    positions when the caller has them already, ``chord`` (k-1,), m, the segments' largest
    sphere-centre displacements (:func:`_chords` of those centres).
    """
    k = len(q)
    if centres is None or tool is None:
        centres, tool, _ = kin.path_geometry(q)
    # radius_arg: the one radius of a uniform model (a float, kept by the arm), else the radii
    uniform = isinstance(kin.radius_arg, float)
    r0 = kin.radius_arg + kin.tracking_margin
    if k == 1:
        chord = np.zeros(1)
        elements = grid.occupied(centres[0], r0)
        first = last = np.zeros(elements.size, dtype=np.int64)
    else:
        if chord is None or len(chord) != k - 1:
            chord = _chords(centres)  # (k-1,)
        inflation = _inflations(chord)
        # the same sums as _inflated_radius(r0, chord), segment by segment; with radii of
        # their own (k-1, n): each sphere's radius, inflated by its segment's bound
        seg_r = float(r0) + inflation if uniform else np.asarray(r0)[None, :] + inflation[:, None]
        elements, first, last = grid.occupied_segments(centres, seg_r)
    return PathSweep(model, q, s, tool, elements, first, last, length, chord, centres)


def _merged(a: FloatArray, b: FloatArray, old: BoolArray, new_at: IntArray) -> FloatArray:
    """Rows of ``a`` (k, ...) at the set entries of ``old`` (k + m,), rows of ``b`` (m, ...) at
    ``new_at`` (m,): what ``np.insert`` makes, in two assignments."""
    out = np.empty((len(old), *a.shape[1:]), dtype=np.float64)
    out[old] = a
    out[new_at] = b
    return out


class _Refiner:
    """Subdivides segments whose spheres move more than MAX_SPHERE_STEP or whose joints jump.

    Holds the samples with their sphere centres, tool positions and ``det J`` (computed for
    all samples of a round at once) so that nothing is computed twice.
    """

    def __init__(self, kin: ArmKinematics, config_at: _ConfigAt, ends: bool = False) -> None:
        self.kin = kin
        self.config_at = config_at
        self.ends = ends
        self.chord: FloatArray | None = None
        """After :meth:`run`: :func:`_chords` (k-1,), m, of the samples it returned, when it
        computed them last (else None)."""

    def run(
        self,
        q: FloatArray,
        s: FloatArray,
        geometry: tuple[FloatArray, FloatArray, FloatArray] | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(q, s, centres, tool, det_J)`` of the refined samples ``q`` (k, nq) at path
        parameters ``s`` (k,) (``geometry``: their centres, tool positions and ``det J`` when
        known); :class:`PathError` if a joint jump remains after MAX_SUBDIVISION rounds."""
        kin = self.kin
        centres, tool, det = kin.path_geometry(q) if geometry is None else geometry
        for _ in range(MAX_SUBDIVISION):
            chord = _chords(centres)
            jump = np.max(np.abs(q[1:] - q[:-1]), axis=1)
            split = np.flatnonzero((chord > MAX_SPHERE_STEP) | (jump > MAX_JOINT_STEP))
            if split.size == 0:
                out = self.refine_ends(q, s, centres, tool, det)
                self.chord = chord if out[0] is q else None
                return out
            sm = 0.5 * (s[split] + s[split + 1])
            close = jump[split] <= MAX_JOINT_STEP
            qm = self.config_at.between_all(sm, q[split], q[split + 1], close, det[split])
            cm, tm, dm = kin.path_geometry(qm)
            # each midpoint right after the start of its segment (np.insert at split + 1)
            new_at = split + 1 + np.arange(split.size)
            old = np.ones(len(q) + split.size, dtype=np.bool_)
            old[new_at] = False
            q = _merged(q, qm, old, new_at)
            s = _merged(s, sm, old, new_at)
            centres = _merged(centres, cm, old, new_at)
            tool = _merged(tool, tm, old, new_at)
            det = _merged(det, dm, old, new_at)
        jump = np.max(np.abs(q[1:] - q[:-1]), axis=1)
        bad = np.flatnonzero(jump > MAX_JOINT_STEP)
        if bad.size:
            j = int(bad[0])
            raise PathError(
                f"joint jump of {math.degrees(float(jump[j])):.0f} deg near "
                f"s = {s[j]:.2f}: the path crosses a singularity or flips branch"
            )
        return self.refine_ends(q, s, centres, tool, det)

    def refine_ends(
        self, q: FloatArray, s: FloatArray, centres: FloatArray, tool: FloatArray, det: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """Extra samples close to the start and the end (END_FRACTIONS of the end segments).

        A segment's spheres are inflated by half its chord, so an arm standing right beside
        another arm's reservation could not leave without seeming to touch it; short end
        segments make the inflation at the standing poses tiny (a departure from, or arrival
        at, a tight spot is modelled as it is).  Used for the planner's own step-asides, the
        moves that must get out of tight spots (only when ``ends`` was set).
        """
        k = len(q)
        if k < 2 or not self.ends:
            return q, s, centres, tool, det
        chord = _chords(centres)
        fr = np.asarray(END_FRACTIONS)
        pieces: list[tuple[int, FloatArray]] = []  # (segment, fractions)
        if k == 2:
            if chord[0] > END_REFINE_CHORD:
                pieces.append((0, np.concatenate([fr, 1.0 - fr[::-1]])))
        else:
            if chord[0] > END_REFINE_CHORD:
                pieces.append((0, fr))
            if chord[-1] > END_REFINE_CHORD:
                pieces.append((k - 2, 1.0 - fr[::-1]))
        if not pieces:
            return q, s, centres, tool, det
        seg = np.concatenate([np.full(len(f), i) for i, f in pieces])
        frac = np.concatenate([f for _, f in pieces])
        sm = s[seg] + frac * (s[seg + 1] - s[seg])
        close = np.ones(len(seg), dtype=np.bool_)
        qm = self.config_at.between_all(sm, q[seg], q[seg + 1], close, det[seg])
        cm, tm, dm = self.kin.path_geometry(qm)
        order = np.argsort(np.concatenate([s, sm]), kind="stable")
        return (
            np.concatenate([q, qm])[order],
            np.concatenate([s, sm])[order],
            np.concatenate([centres, cm])[order],
            np.concatenate([tool, tm])[order],
            np.concatenate([det, dm])[order],
        )


class _ConfigAt:
    """Configuration at path parameter ``s``, seeded by a neighbouring sample."""

    def __call__(self, s: float, seed: FloatArray) -> FloatArray:  # pragma: no cover - protocol
        raise NotImplementedError

    def between(self, s: float, qa: FloatArray, qb: FloatArray, close: bool) -> FloatArray:
        """Configuration at ``s`` between samples ``qa`` and ``qb`` (``close``: on one branch)."""
        return self(s, qa)

    def between_all(
        self, s: FloatArray, qa: FloatArray, qb: FloatArray, close: BoolArray, det_a: FloatArray
    ) -> FloatArray:
        """:meth:`between` of many midpoints (``det_a``: ``det J`` at each ``qa``)."""
        return np.stack(
            [
                self.between(sv, a, b, c)
                for sv, a, b, c in zip(s.tolist(), qa, qb, close.tolist(), strict=True)
            ]
        )


class _LinearConfigAt(_ConfigAt):
    """IK along the straight tool line from ``X0`` to ``X1`` (slerped orientation)."""

    def __init__(self, kin: ArmKinematics, X0: FloatArray, X1: FloatArray) -> None:
        self.kin = kin
        self.p0 = X0[:3, 3].copy()
        self.p1 = X1[:3, 3].copy()
        self.R0 = X0[:3, :3].copy()
        self.R1 = X1[:3, :3].copy()
        self.w = pin.log3(self.R0.T @ X1[:3, :3])

    def pose(self, s: float) -> FloatArray:
        X = np.eye(4)
        if s == 1.0:  # the target itself, not its rounded interpolation
            X[:3, :3] = self.R1
            X[:3, 3] = self.p1
            return X
        X[:3, :3] = self.R0 @ pin.exp3(s * self.w)
        X[:3, 3] = self.p0 + s * (self.p1 - self.p0)
        return X

    def poses(self, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Tool rotations (k, 3, 3) and positions (k, 3) in W at path parameters ``s`` (k,)."""
        s = np.asarray(s, dtype=np.float64)
        angle = float(np.linalg.norm(self.w))
        if angle < 1e-12:
            R = np.broadcast_to(self.R0, (len(s), 3, 3)).copy()
        else:
            axis = self.w / angle
            K = np.array(
                [[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]]
            )
            a = (s * angle)[:, None, None]
            R = self.R0 @ (np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K))
        p = self.p0 + s[:, None] * (self.p1 - self.p0)
        end = s == 1.0  # the target itself: the end configuration a function of it alone
        if end.any():
            R[end] = self.R1
            p[end] = self.p1
        return R, p

    def between_all(
        self, s: FloatArray, qa: FloatArray, qb: FloatArray, close: BoolArray, det_a: FloatArray
    ) -> FloatArray:
        """Closed-form midpoints nearest the mean of their neighbours where that stays on the
        branch of ``qa`` (joint step, sign of ``det J``); the rest by :meth:`between`."""
        kin = self.kin
        if kin.closed_form is None or len(s) < 2:
            return super().between_all(s, qa, qb, close, det_a)
        R, p = self.poses(s)
        got = kin.ik_nearest(R, p, 0.5 * (qa + qb))
        assert got is not None
        qm, ok = got
        ok &= close & (np.abs(qm - qa).max(axis=1) <= MAX_JOINT_STEP)
        if ok.any():
            _, _, dm = kin.path_geometry(qm[ok])
            same = (np.abs(det_a[ok]) < SINGULAR_DET) | (np.abs(dm) < SINGULAR_DET)
            same |= (det_a[ok] > 0) == (dm > 0)
            ok[np.flatnonzero(ok)[~same]] = False
        for i in np.flatnonzero(~ok).tolist():
            qm[i] = self.between(float(s[i]), qa[i], qb[i], bool(close[i]))
        return qm

    def __call__(self, s: float, seed: FloatArray) -> FloatArray:
        res = self.kin.ik(self.pose(s), seed)
        if res.q is None:
            p = self.pose(s)[:3, 3] * 1000
            raise PathError(
                f"unreachable at s = {s:.2f} (tool at {p[0]:.0f}, {p[1]:.0f}, {p[2]:.0f} mm): "
                f"{res.reason.removeprefix('unreachable: ')}"
            )
        return res.q

    def predicted(
        self, s: float, prev: FloatArray, guess: FloatArray, prev_det: float | None = None
    ) -> tuple[FloatArray, float | None]:
        """IK at ``s`` started from ``guess`` (a prediction near ``prev``, the neighbouring
        sample), and its ``det J``.

        The result is kept only if it stays on ``prev``'s branch (no joint step larger than
        MAX_JOINT_STEP, same sign of ``det J``, ``prev_det`` when the caller knows it), else
        IK starts from ``prev`` itself, as it would without a prediction (then the returned
        ``det J`` is None: not computed).
        """
        kin = self.kin
        res = kin.ik(self.pose(s), guess)
        if res.q is not None and float(np.abs(res.q - prev).max()) <= MAX_JOINT_STEP:
            d0 = kin.jacobian_det(prev) if prev_det is None else prev_det
            d1 = kin.jacobian_det(res.q)
            if abs(d0) < SINGULAR_DET or abs(d1) < SINGULAR_DET or (d0 > 0) == (d1 > 0):
                return res.q, d1
        return self(s, prev), None

    def between(self, s: float, qa: FloatArray, qb: FloatArray, close: bool) -> FloatArray:
        if not close:
            return self(s, qa)
        return self.predicted(s, qa, 0.5 * (qa + qb))[0]


def _checked_q_target(kin: ArmKinematics, q_target: FloatArray, X_target: FloatArray) -> FloatArray:
    """``q_target`` (rad) after checking that it puts the tool at ``X_target``; else PathError."""
    qt = np.asarray(q_target, dtype=np.float64)
    X_end = kin.fk(qt)
    pos_err = float(np.linalg.norm(X_end[:3, 3] - X_target[:3, 3]))
    rot_err = float(np.linalg.norm(pin.log3(X_end[:3, :3].T @ X_target[:3, :3])))
    if pos_err > TARGET_POSITION_TOL or rot_err > TARGET_ROTATION_TOL:
        raise PathError(
            f"q_target does not reach the target pose ({pos_err * 1000:.1f} mm, "
            f"{math.degrees(rot_err):.2f} deg away)"
        )
    return qt


def _limit_excess(q: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """How far (rad) each joint of the samples ``q`` (r, m, nq) of ``r`` segments, ``m`` equally
    spaced samples each, goes past its limit (negative: the margin left), with the extremum
    between neighbouring samples estimated by the parabola through three of them."""
    margin = np.minimum(q - lo, hi - q)  # (r, m, nq)
    excess = -margin
    a, b, c = margin[:, :-2], margin[:, 1:-1], margin[:, 2:]
    curv = a - 2.0 * b + c
    dip = (b <= a) & (b <= c) & (curv > 0.0)  # a local minimum of the margin
    vertex = b - (c - a) ** 2 / (8.0 * np.where(dip, curv, 1.0))
    excess[:, 1:-1] = np.maximum(excess[:, 1:-1], np.where(dip, -vertex, -np.inf))
    out: FloatArray = excess
    return out


def _check_limits_between(
    kin: ArmKinematics, cfg: _LinearConfigAt, q: FloatArray, s: FloatArray
) -> None:
    """Refuse a sampled straight tool line whose joints pass a limit between samples.

    Only segments with a joint sampled within LIMIT_WATCH (plus the joint's own step over the
    segment) of a limit are looked at: each is cut into LIMIT_SUBSAMPLES pieces, solved in
    closed form nearest the interpolation of its ends (by damped least squares for an arm
    without a closed form), and the joint curves' extrema between sub-samples are estimated by
    parabolas.  The controller solves the line every
    sampling period, so a line that leaves the limits anywhere is one it cannot follow.
    """
    lo, hi = kin.q_lower, kin.q_upper
    margin = np.minimum(q - lo, hi - q)
    # a joint that moves fast over the segment may bend further between its samples
    watch = LIMIT_WATCH + np.abs(q[1:] - q[:-1])
    seg = np.flatnonzero((np.minimum(margin[:-1], margin[1:]) < watch).any(axis=1))
    if seg.size == 0:
        return
    n = LIMIT_SUBSAMPLES
    qa, qb = q[seg], q[seg + 1]
    frac = np.arange(n + 1) / n
    sm = (s[seg, None] + frac * (s[seg + 1] - s[seg])[:, None]).ravel()
    near = (qa[:, None, :] + frac[None, :, None] * (qb - qa)[:, None, :]).reshape(-1, kin.nq)
    R, p = cfg.poses(sm)
    # the segment ends solved again too: a damped least squares sample is clamped to the limits
    got = kin.ik_nearest(R, p, near, limits=False)
    if got is None:  # no closed form: damped least squares inside each segment
        inner = np.tile(frac, len(seg))
        qm = near.copy()
        for i in np.flatnonzero((inner > 0.0) & (inner < 1.0)).tolist():
            qm[i] = cfg(float(sm[i]), near[i])
    else:
        qm, exists = got
        if not bool(exists.all()):
            i = int(np.flatnonzero(~exists)[0])
            raise PathError(
                f"unreachable at s = {sm[i]:.2f}: the straight tool line leaves the arm's "
                "reach between samples"
            )
    rows = qm.reshape(len(seg), n + 1, kin.nq)
    excess = _limit_excess(rows, lo, hi)
    worst = np.unravel_index(int(np.argmax(excess)), excess.shape)
    if excess[worst] <= LIMIT_TOLERANCE:
        return
    r, k, j = (int(x) for x in worst)
    s_at = float(sm[r * (n + 1) + k])
    side = hi[j] if rows[r, k, j] > 0.5 * (lo[j] + hi[j]) else lo[j]
    raise PathError(
        f"the straight tool line passes joint {j + 1}'s limit ({math.degrees(float(side)):+.2f}"
        f" deg) by {math.degrees(float(excess[worst])):.3f} deg near s = {s_at:.2f}: the "
        "controller cannot follow it"
    )


def _check_one_branch(kin: ArmKinematics, det: FloatArray, s: FloatArray) -> None:
    """Refuse a sampled straight tool line whose samples lie on different IK branches.

    ``det`` holds ``det J`` of every sample (0 for an arm with other than 6 joints).  Between
    branches lies a singular surface (``det J = 0``): following the line across it needs
    unbounded joint speed (e.g. the wrist's R and T turning half a turn near B = 0), so the
    controller's 1-sample-per-period IK cannot track it, while 25 mm samples seeded by their
    neighbour can hop over it onto the other branch and look smooth.
    """
    if kin.nq != 6:
        return
    sign = np.where(np.abs(det) < SINGULAR_DET, 0, np.sign(det)).astype(np.int64)
    nz = np.flatnonzero(sign)
    if nz.size < 2:
        return
    change = np.flatnonzero(sign[nz[1:]] != sign[nz[:-1]])
    if change.size:
        i = int(change[0])
        raise PathError(
            f"the straight tool line crosses a singularity between s = {s[nz[i]]:.2f} and "
            f"s = {s[nz[i + 1]]:.2f}: the controller cannot follow it on one IK branch"
        )


def sweep_linear(
    kin: ArmKinematics,
    grid: VoxelGrid,
    q_start: FloatArray,
    X_target: FloatArray,
    step: float = PATH_STEP,
    q_target: FloatArray | None = None,
    refine_ends: bool = False,
) -> PathSweep:
    """Straight tool line from the pose at ``q_start`` to ``X_target`` (4x4 in W).

    ``q_target``, when given, is the configuration the arm is known to end in (the last sample
    is replaced by it after checking it reaches the same pose).  ``refine_ends``: extra
    samples near both ends (:meth:`_Refiner.refine_ends`).
    """
    qt = None if q_target is None else _checked_q_target(kin, q_target, X_target)
    X0 = kin.fk(q_start)
    cfg = _LinearConfigAt(kin, X0, X_target)
    length = float(np.linalg.norm(cfg.p1 - cfg.p0))
    angle = float(np.linalg.norm(cfg.w))
    n = max(1, math.ceil(length / step - 1e-9), math.ceil(angle / ROTATION_STEP - 1e-9))
    s_all = np.linspace(0.0, 1.0, n + 1)
    q0 = np.asarray(q_start, dtype=np.float64)
    closed = _follow_closed_form(kin, cfg, q0, s_all, qt)
    refiner = _Refiner(kin, cfg, refine_ends)
    if closed is not None:
        q, geometry = closed
        q, s_arr, centres, tool, det = refiner.run(q, s_all, geometry)
    else:
        q_list = _follow_iterative(cfg, q0, s_all)
        if qt is not None:
            q_list[-1] = qt
        q, s_arr, centres, tool, det = refiner.run(np.stack(q_list), s_all)
    _check_limits_between(kin, cfg, q, s_arr)
    _check_one_branch(kin, det, s_arr)
    return sweep_samples(kin, grid, q, s_arr, "linear", length, centres, tool, refiner.chord)


def _follow_iterative(cfg: _LinearConfigAt, q0: FloatArray, s_all: FloatArray) -> list[FloatArray]:
    """Samples at ``s_all`` by damped least squares, each seeded from the samples before it."""
    q_list = [q0]
    last_det: float | None = None
    for i, sv in enumerate(s_all[1:].tolist()):
        prev = q_list[-1]
        if i == 0:
            q_list.append(cfg(sv, prev))
            continue
        # seeded by the previous samples extrapolated (linear, then quadratic): fewer IK
        # iterations than from the previous sample itself
        guess = 2.0 * prev - q_list[-2] if i == 1 else 3.0 * (prev - q_list[-2]) + q_list[-3]
        qi, last_det = cfg.predicted(sv, prev, guess, last_det)
        q_list.append(qi)
    return q_list


def _follow_closed_form(
    kin: ArmKinematics,
    cfg: _LinearConfigAt,
    q0: FloatArray,
    s_all: FloatArray,
    q_target: FloatArray | None,
) -> tuple[FloatArray, tuple[FloatArray, FloatArray, FloatArray]] | None:
    """Samples at ``s_all`` by closed-form IK, each the solution nearest the one before, with
    their geometry (:meth:`ArmKinematics.path_geometry`); None (use damped least squares)
    for an arm without a closed form, or unless every sample exists inside the limits, no
    joint steps more than MAX_JOINT_STEP and ``det J`` keeps its sign: then the nearest
    solution is the only one on the branch of the sample before it, the one damped least
    squares seeded by that sample converges to."""
    if kin.closed_form is None:
        return None
    R, p = cfg.poses(s_all[1:])
    got = kin.ik_follow(R, p, q0)
    if got is None or not bool(got[1].all()):
        return None
    q = np.concatenate([q0[None, :], got[0]])
    if q_target is not None:
        q[-1] = q_target
    if float(np.abs(np.diff(q, axis=0)).max()) > MAX_JOINT_STEP:
        return None
    geometry = kin.path_geometry(q)
    det = geometry[2]
    sign = np.where(np.abs(det) < SINGULAR_DET, 0, np.sign(det))
    nz = sign[sign != 0]
    if nz.size and bool((nz != nz[0]).any()):
        return None
    return q, geometry


class _JointConfigAt(_ConfigAt):
    def __init__(self, q0: FloatArray, q1: FloatArray) -> None:
        self.q0 = q0
        self.q1 = q1

    def __call__(self, s: float, seed: FloatArray) -> FloatArray:
        return np.asarray(self.q0 + s * (self.q1 - self.q0), dtype=np.float64)


def sweep_joint(
    kin: ArmKinematics,
    grid: VoxelGrid,
    q_start: FloatArray,
    q_target: FloatArray,
    refine_ends: bool = False,
) -> PathSweep:
    """Straight line in joint space from ``q_start`` to ``q_target`` (rad); ``refine_ends``
    as for :func:`sweep_linear`."""
    q0 = np.asarray(q_start, dtype=np.float64)
    q1 = np.asarray(q_target, dtype=np.float64)
    cfg = _JointConfigAt(q0, q1)
    n = max(1, math.ceil(float(np.max(np.abs(q1 - q0))) / 0.05))
    s_list = [float(v) for v in np.linspace(0.0, 1.0, n + 1)]
    q_list = [cfg(sv, q0) for sv in s_list]
    refiner = _Refiner(kin, cfg, refine_ends)
    q, s_arr, centres, tool, _ = refiner.run(np.stack(q_list), np.array(s_list))
    length = float(np.sum(np.linalg.norm(np.diff(tool, axis=0), axis=1)))
    return sweep_samples(kin, grid, q, s_arr, "joint", length, centres, tool, refiner.chord)


def sweep_rest(kin: ArmKinematics, grid: VoxelGrid, q: FloatArray) -> PathSweep:
    """The 'path' of an arm standing still at ``q``: one sample, its own occupancy."""
    qa = np.asarray(q, dtype=np.float64)[None, :]
    return sweep_samples(kin, grid, qa, np.zeros(1), "rest", 0.0)
