"""Arm kinematics in the workspace frame W, on Pinocchio: FK, link-sphere centres, IK.

One :class:`ArmKinematics` per arm of a cell: the immutable ``pin.Model`` and its own
``pin.Data`` workspace (not thread-safe; one per planner).  Poses are 4x4 matrices in W (m);
joint vectors ``q`` have shape ``(nq,)`` in rad.

Speed: one configuration goes through Pinocchio; many at once (the samples of a path) through
:class:`cospace.server.core.chain.SerialChain` in numpy (``*_batch`` methods).  The IK iteration
solves its 6x6 system with NumPy's LAPACK gufunc directly: ``np.linalg.solve`` spends ~9 µs of its
~10 µs per call in Python-level checks (measured, NumPy 2.4), half an IK iteration.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from cospace.robots.description import TOOL_FRAME, LinkSphereModel, RobotDescription
from cospace.robots.linalg import raw_solve
from cospace.server.core.analytic_ik import ClosedFormIk, closed_form_ik
from cospace.server.core.chain import SerialChain

FloatArray = npt.NDArray[np.float64]


def _raw_det() -> Callable[[FloatArray], float]:
    """``det`` of one square matrix through the gufunc behind ``np.linalg.det`` (see
    :func:`_raw_solve`; ~1 µs instead of ~3 µs)."""
    try:
        umath_linalg = importlib.import_module("numpy.linalg._umath_linalg")
        det1 = umath_linalg.det
    except (ImportError, AttributeError):  # pragma: no cover - other NumPy builds
        return lambda a: float(np.linalg.det(a))

    def det(a: FloatArray) -> float:
        return float(det1(a, signature="d->d"))

    return det


_solve = raw_solve()
_det = _raw_det()

IK_POSITION_TOL = 1e-5
"""IK success: tool position error below 10 µm ..."""
IK_ROTATION_TOL = 1e-4
"""... and orientation error below 0.1 mrad."""
IK_MAX_ITER = 100
BATCH_MIN = 2
"""Up to this many configurations, :meth:`ArmKinematics.path_geometry` goes through Pinocchio
one by one (cheaper than the fixed cost of the numpy batch)."""
PREFETCH_LIMIT = 20000
"""Configurations :meth:`ArmKinematics.prefetch_sphere_centres` keeps (200 s of a 10 ms
controller; ~13 MB for 28 spheres)."""
IK_DAMPING = 1e-6


def _tool_reach(model: pin.Model, tool_frame_id: int) -> float:
    """See :attr:`ArmKinematics.tool_reach`."""
    frame = model.frames[tool_frame_id]
    length = float(np.linalg.norm(frame.placement.translation))
    j = int(frame.parentJoint)
    while j > 0:
        if not model.joints[j].shortname().startswith(("JointModelR", "JointModelRevolute")):
            return float("inf")
        length += float(np.linalg.norm(model.jointPlacements[j].translation))
        j = int(model.parents[j])
    return length


@dataclass(frozen=True)
class IkResult:
    """Outcome of an IK query: ``q`` (rad) when reachable, else ``None`` with ``reason``."""

    q: FloatArray | None
    reason: str = ""
    iterations: int = 0

    @property
    def reachable(self) -> bool:
        """True when ``q`` reaches the pose within the tolerances and joint limits."""
        return self.q is not None


class ArmKinematics:
    """Kinematics of one arm placed in the cell at ``X_WB``.

    Args:
        robot: the arm model's description.
        X_WB: base pose in W (4x4, m).
        sphere_radius: LMS sphere radius (m) of the ``uniform`` sphere model.
        sphere_model: ``uniform`` (every sphere of ``sphere_radius``) or ``fitted`` (each
            link's spheres with their own radii; :mod:`cospace.robots.sphere_fit`).
    """

    def __init__(
        self,
        robot: RobotDescription,
        X_WB: FloatArray,
        sphere_radius: float,
        sphere_model: str = "uniform",
    ) -> None:
        self.robot = robot
        self.model: pin.Model = robot.build_pin_model()
        self.data: pin.Data = self.model.createData()
        self.nq: int = int(self.model.nq)
        self.X_WB = np.asarray(X_WB, dtype=np.float64)
        self._oMb = pin.SE3(self.X_WB[:3, :3].copy(), self.X_WB[:3, 3].copy())
        self._bMo = self._oMb.inverse()
        self.tool_frame_id: int = int(self.model.getFrameId(TOOL_FRAME))
        self.q_lower: FloatArray = np.array(self.model.lowerPositionLimit, dtype=np.float64)
        self.q_upper: FloatArray = np.array(self.model.upperPositionLimit, dtype=np.float64)
        self.lms: LinkSphereModel = robot.sphere_model(sphere_model, sphere_radius)
        self.sphere_radii: FloatArray = np.array(self.lms.radii, dtype=np.float64)
        """Radius (m) of each link sphere (n,): what occupancy uses."""
        self.sphere_radii.setflags(write=False)
        self.radius_arg: float | FloatArray = (
            float(self.sphere_radii[0]) if self.lms.uniform else self.sphere_radii
        )
        """The radii to give :meth:`VoxelGrid.occupied` (m): the one radius of a uniform model
        (the grid's one-radius path), else :attr:`sphere_radii`."""
        self.tracking_margin = 0.0
        """Extra radius (m) every sweep reserves around the modelled spheres for the controller's
        deviation from the modelled path (cell file ``tracking_margin_mm``); occupancy checks use
        the plain radius, so a deviation within it stays inside the reservation."""
        # Each sphere centre expressed in its parent *joint* frame, grouped per joint, so that
        # sphere centres need only the joint placements of forwardKinematics.
        joints = []
        local = np.empty((self.lms.count, 3))
        for i, (frame, c) in enumerate(zip(self.lms.frames, self.lms.centres, strict=True)):
            f = self.model.frames[int(self.model.getFrameId(frame))]
            joints.append(int(f.parentJoint))
            local[i] = f.placement.act(np.asarray(c, dtype=np.float64))
        self._sphere_joint = np.array(joints, dtype=np.int64)
        self._sphere_local = local
        self._sphere_local_h = np.concatenate([local, np.ones((len(local), 1))], axis=1)
        tool = self.model.frames[self.tool_frame_id]
        self._tool_joint = np.array([int(tool.parentJoint)], dtype=np.int64)
        self._tool_local = np.asarray(tool.placement.translation, dtype=np.float64)[None, :]
        self._tool_local_h = np.concatenate([self._tool_local, np.ones((1, 1))], axis=1)
        self._det_memo: tuple[bytes, float] = (b"", 0.0)
        """:meth:`jacobian_det` of the configuration it was last asked for (its bytes)."""
        self.chain: SerialChain | None = SerialChain.from_model(self.model, self.X_WB)
        """Batched FK of the arm placed in W, or None (then the batch methods loop)."""
        self._damping = IK_DAMPING * np.eye(6)
        self._prefetched: dict[bytes, FloatArray] = {}
        self.closed_form: ClosedFormIk | None = closed_form_ik(self.model, self.tool_frame_id)
        """Closed-form IK when the arm has a spherical wrist (HP3J, UPJ) or UR geometry (UR3,
        UR5), else None (damped least squares only)."""
        self._R_BW = self.X_WB[:3, :3].T.copy()
        self.tool_reach: float = _tool_reach(self.model, self.tool_frame_id)
        """Upper bound (m) of the tool frame's distance from the base origin in any
        configuration: the sum of the link offsets from the base to the tool (triangle
        inequality; revolute joints keep their origins' distances).  ``inf`` for an arm with a
        joint of another kind (a prismatic joint's travel is not in its placement)."""

    # ----------------------------------------------------------------- forward
    @property
    def sphere_joints(self) -> npt.NDArray[np.int64]:
        """Index of the joint (Pinocchio) carrying each link sphere (n,)."""
        return self._sphere_joint

    @property
    def sphere_offsets(self) -> FloatArray:
        """Each link sphere's centre in its joint's frame (n, 3), m."""
        return self._sphere_local

    def within_limits(self, q: FloatArray, tol: float = 1e-9) -> bool:
        """True when every joint of ``q`` is inside its limits."""
        return bool(np.all(q >= self.q_lower - tol) and np.all(q <= self.q_upper + tol))

    def fk(self, q: FloatArray) -> FloatArray:
        """Tool pose ``X_WT`` (4x4, m) at configuration ``q`` (rad)."""
        pin.forwardKinematics(self.model, self.data, q)
        oMf = pin.updateFramePlacement(self.model, self.data, self.tool_frame_id)
        X = self._oMb * oMf
        return np.asarray(X.homogeneous, dtype=np.float64)

    def prefetch_sphere_centres(self, qs: FloatArray) -> None:
        """Compute the sphere centres of configurations ``qs`` (k, nq), rad, in one batch, for
        :meth:`sphere_centres` to return when asked for exactly one of them (the samples of a
        motion known in advance, e.g. a simulated controller's).  Replaces the previous batch;
        at most :data:`PREFETCH_LIMIT` configurations are kept."""
        qs = np.ascontiguousarray(qs, dtype=np.float64).reshape(-1, self.nq)[:PREFETCH_LIMIT]
        centres = self.sphere_centres_batch(qs)
        centres.setflags(write=False)
        self._prefetched = {q.tobytes(): c for q, c in zip(qs, centres, strict=True)}

    def prefetched_centres(self, q: FloatArray) -> FloatArray | None:
        """The prefetched sphere centres (n, 3), W, m, of exactly ``q``, or None."""
        if not self._prefetched:
            return None
        return self._prefetched.get(np.asarray(q, dtype=np.float64).tobytes())

    def sphere_centres(self, q: FloatArray) -> FloatArray:
        """LMS sphere centres (n, 3) in W (m) at configuration ``q``."""
        if self._prefetched:
            hit = self._prefetched.get(np.asarray(q, dtype=np.float64).tobytes())
            if hit is not None:
                return hit
        pin.forwardKinematics(self.model, self.data, q)
        H = np.array([M.homogeneous for M in self.data.oMi])
        p_B = (H[self._sphere_joint, :3] @ self._sphere_local_h[:, :, None])[:, :, 0]
        out: FloatArray = p_B @ self.X_WB[:3, :3].T + self.X_WB[:3, 3]
        return out

    def sphere_centres_batch(self, qs: FloatArray) -> FloatArray:
        """LMS sphere centres (k, n, 3) in W (m) of configurations ``qs`` (k, nq)."""
        qs = np.asarray(qs, dtype=np.float64).reshape(-1, self.nq)
        if self.chain is None:
            return np.stack([self.sphere_centres(q) for q in qs])
        pl = self.chain.placements(qs)
        return self.chain.points(pl, self._sphere_joint, self._sphere_local, self._sphere_local_h)

    def _centres_and_tool(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """:meth:`sphere_centres` (n, 3) and the tool position of :meth:`fk` (3,), W, m, at
        ``q`` (rad) from one Pinocchio forward pass (the same values as the two calls)."""
        if self._prefetched:
            hit = self._prefetched.get(np.asarray(q, dtype=np.float64).tobytes())
            if hit is not None:
                return hit, self.fk(q)[:3, 3]
        pin.forwardKinematics(self.model, self.data, q)
        H = np.array([M.homogeneous for M in self.data.oMi])
        p_B = (H[self._sphere_joint, :3] @ self._sphere_local_h[:, :, None])[:, :, 0]
        centres: FloatArray = p_B @ self.X_WB[:3, :3].T + self.X_WB[:3, 3]
        oMf = pin.updateFramePlacement(self.model, self.data, self.tool_frame_id)
        X = self._oMb * oMf
        return centres, np.asarray(X.homogeneous, dtype=np.float64)[:3, 3]

    def path_geometry(self, qs: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Sphere centres (k, n, 3) and tool positions (k, 3) in W, m, and ``det J`` (k,) of
        the tool Jacobian (m and rad; 0 for an arm with other than 6 joints), at ``qs``."""
        qs = np.asarray(qs, dtype=np.float64).reshape(-1, self.nq)
        if self.chain is None or self.nq != 6 or len(qs) <= BATCH_MIN:
            both = [self._centres_and_tool(q) for q in qs]
            centres = np.stack([c for c, _ in both])
            tool = np.stack([t for _, t in both])
            return centres, tool, np.array([self.jacobian_det(q) for q in qs])
        pl = self.chain.placements(qs)
        centres = self.chain.points(
            pl, self._sphere_joint, self._sphere_local, self._sphere_local_h
        )
        tool = self.chain.points(pl, self._tool_joint, self._tool_local, self._tool_local_h)[:, 0]
        return centres, tool, self.chain.jacobian_det(pl, tool)

    def jacobian_det(self, q: FloatArray) -> float:
        """``det`` of the 6x6 tool Jacobian (``LOCAL``, m and rad) at ``q``; 0 unless nq = 6."""
        if self.nq != 6:
            return 0.0
        key = np.asarray(q, dtype=np.float64).tobytes()
        if self._det_memo[0] == key:  # a path sample's det is often asked for twice
            return self._det_memo[1]
        J = pin.computeFrameJacobian(
            self.model, self.data, q, self.tool_frame_id, pin.ReferenceFrame.LOCAL
        )
        det = _det(J)
        self._det_memo = (key, det)
        return det

    # ----------------------------------------------------------------- inverse
    def ik_nearest(
        self, R_WT: FloatArray, p_WT: FloatArray, near: FloatArray, limits: bool = True
    ) -> tuple[FloatArray, npt.NDArray[np.bool_]] | None:
        """Closed-form IK of tool poses ``R_WT`` (k, 3, 3), ``p_WT`` (k, 3) in W (m): per pose
        the solution nearest ``near[i]`` (joint-wise whole turns folded towards it).  Returns
        ``(q, ok)`` (``ok``: exists, and within the limits unless ``limits`` is False), or None
        without a closed form."""
        cf = self.closed_form
        if cf is None:
            return None
        near = np.asarray(near, dtype=np.float64)
        R_B = self._R_BW @ R_WT
        p_B = (p_WT - self.X_WB[:3, 3]) @ self._R_BW.T
        cand, exists = cf.solutions(R_B, p_B, near)
        d = cand - near[:, None, :]
        d -= 2.0 * np.pi * np.round(d / (2.0 * np.pi))
        dist = np.where(exists, np.einsum("kbj,kbj->kb", d, d), np.inf)
        b = np.argmin(dist, axis=1)
        idx = np.arange(len(near))
        q = near + d[idx, b]
        ok = exists[idx, b]
        if limits:
            ok &= np.all((q >= self.q_lower - 1e-9) & (q <= self.q_upper + 1e-9), axis=1)
        return q, ok

    def ik_follow(
        self, R_WT: FloatArray, p_WT: FloatArray, q_start: FloatArray
    ) -> tuple[FloatArray, npt.NDArray[np.bool_]] | None:
        """Closed-form IK along tool poses ``R_WT`` (k, 3, 3), ``p_WT`` (k, 3) in W (m): each
        solution the one nearest the solution before it (the first nearest ``q_start``), as
        damped least squares seeded by the previous sample converges to.  Returns ``(q, ok)``
        (``ok``: exists and within the limits), or None for an arm without a closed form."""
        cf = self.closed_form
        if cf is None:
            return None
        R_B = self._R_BW @ R_WT
        p_B = (p_WT - self.X_WB[:3, 3]) @ self._R_BW.T
        return cf.follow(R_B, p_B, np.asarray(q_start, dtype=np.float64))

    def ik(self, X_WT: FloatArray, q_seed: FloatArray, max_iter: int = IK_MAX_ITER) -> IkResult:
        """Configuration reaching tool pose ``X_WT`` (4x4, m), nearest the branch of ``q_seed``.

        Damped least squares on the SE(3) error in the tool frame, started at ``q_seed`` (so
        neighbouring samples along a path stay on one branch), joints clamped to their limits at
        every step.  Returns an :class:`IkResult`; an unreachable pose is a result with a reason,
        never an exception.
        """
        target_B = self._bMo * pin.SE3(X_WT[:3, :3].copy(), X_WT[:3, 3].copy())
        lo, hi = self.q_lower, self.q_upper
        q = np.minimum(np.maximum(np.asarray(q_seed, dtype=np.float64), lo), hi)
        model, data, fid = self.model, self.data, self.tool_frame_id
        local = pin.ReferenceFrame.LOCAL
        tol_p2 = IK_POSITION_TOL * IK_POSITION_TOL
        tol_r2 = IK_ROTATION_TOL * IK_ROTATION_TOL
        err = np.zeros(6)
        for it in range(1, max_iter + 1):
            pin.forwardKinematics(model, data, q)
            M = pin.updateFramePlacement(model, data, fid).actInv(target_B)
            err = pin.log6(M).vector
            e = err.tolist()
            if (
                e[0] * e[0] + e[1] * e[1] + e[2] * e[2] < tol_p2
                and e[3] * e[3] + e[4] * e[4] + e[5] * e[5] < tol_r2
            ):
                return IkResult(q, iterations=it)
            A = pin.Jlog6(M) @ pin.computeFrameJacobian(model, data, q, fid, local)
            dq = A.T @ _solve(A @ A.T + self._damping, err)
            step = float(np.abs(dq).max())
            if step > 0.5:  # keep steps small so the solution stays on the seed's branch
                dq *= 0.5 / step
            q = np.minimum(np.maximum(q + dq, lo), hi)
        pos_err = float(np.linalg.norm(err[:3]))
        rot_err = float(np.linalg.norm(err[3:]))
        return IkResult(
            None,
            reason=(
                f"unreachable: no joint solution inside the limits from this seed "
                f"(residual {pos_err * 1000:.1f} mm, {np.degrees(rot_err):.2f} deg)"
            ),
            iterations=max_iter,
        )
