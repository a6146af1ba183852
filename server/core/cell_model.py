"""The cell as the planner sees it: arms with kinematics, the common workspace grid, the EWS rule.

Built once from a validated :class:`robots.cell.CellConfig`; immutable afterwards except for
the Pinocchio ``Data`` workspaces inside each :class:`ArmKinematics`.

Partition (paper §4): the common workspace (CWS) is the box of the cell file, cut into elements
of ``voxel_mm``.  Every other point of the cell belongs to the external workspace (EWS) of the
arm whose base is nearest (horizontal distance).  A configuration whose link spheres reach into
*another* arm's EWS is out of workspace: that rule is what makes "collisions happen only in the
CWS" true, so it is enforced on every sample of every path.  With ``common = "derive"`` the CWS is
every element two or more arms can reach and there is no EWS rule (safe by construction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from robots.cell import CellConfig, box_m
from robots.description import load_robot
from robots.frames import MM
from server.core.grid import VoxelGrid
from server.core.kinematics import ArmKinematics
from server.core.paths import PathError, PathSweep, sweep_joint, sweep_linear, sweep_rest

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

OCCUPANCY_CACHE = 64
"""Configurations per arm whose occupancy is kept (oldest dropped first)."""
REACH_SAMPLES = 4000
"""Random configurations used to bound each arm's reach (fixed seed: deterministic)."""


class OutOfWorkspace(PathError):
    """A path that would bring an arm into another arm's external workspace."""


@dataclass(frozen=True)
class ArmInCell:
    """One arm of the cell: index, name, kinematics, path model, reach (m) about its base."""

    index: int
    name: str
    kin: ArmKinematics
    path_model: str
    base_xy: FloatArray
    reach: float
    home_q: FloatArray


class CellModel:
    """Arms, grid and partition of one cell (see module docstring)."""

    def __init__(self, config: CellConfig) -> None:
        self.config = config
        radius = config.workspace.sphere_radius_mm * MM
        self.sphere_radius = radius
        arms: list[ArmInCell] = []
        rng = np.random.default_rng(20130101)
        for i, a in enumerate(config.arms):
            kin = ArmKinematics(load_robot(a.model), a.X_WB, radius)
            kin.tracking_margin = config.workspace.tracking_margin_mm * MM
            qs = rng.uniform(kin.q_lower, kin.q_upper, size=(REACH_SAMPLES, kin.nq))
            base = a.X_WB[:3, 3]
            reach = max(
                float(np.max(np.linalg.norm(kin.sphere_centres(q) - base, axis=1))) for q in qs
            )
            home = a.home_q if a.home_q is not None else np.zeros(kin.nq)
            if home.shape != (kin.nq,):
                raise ValueError(f"arms.{i}.home_q_deg: expected {kin.nq} joint values")
            arms.append(
                ArmInCell(i, a.name, kin, a.path_model, base[:2].copy(), reach * 1.02, home)
            )
        self.arms = tuple(arms)
        size = config.workspace.voxel_mm * MM
        common = config.workspace.common
        self.derived = common == "derive"
        if common == "derive":
            lo = np.min([arm.kin.X_WB[:3, 3] - arm.reach - radius for arm in arms], axis=0)
            hi = np.max([arm.kin.X_WB[:3, 3] + arm.reach + radius for arm in arms], axis=0)
            grid = VoxelGrid.covering(lo, hi, size)
            reach_count = np.zeros(grid.count, dtype=np.int64)
            for arm in arms:
                d = np.linalg.norm(grid.centres - arm.kin.X_WB[:3, 3], axis=1)
                reach_count += d <= arm.reach + radius + grid.r_wcms
            mask = reach_count >= 2
            if np.any(mask):
                # crop the grid to the box of the common elements: cost scales with what is shared
                idx = np.argwhere(mask.reshape(grid.shape))
                i0, i1 = idx.min(axis=0), idx.max(axis=0) + 1
                cropped = VoxelGrid(
                    grid.lo + i0 * size,
                    (int(i1[0] - i0[0]), int(i1[1] - i0[1]), int(i1[2] - i0[2])),
                    size,
                )
                mask = mask.reshape(grid.shape)[
                    i0[0] : i1[0], i0[1] : i1[1], i0[2] : i1[2]
                ].reshape(-1)
                grid = cropped
            self.common_mask: BoolArray = mask
        else:
            lo, hi = box_m(common)
            grid = VoxelGrid.covering(lo, hi, size)
            self.common_mask = np.ones(grid.count, dtype=np.bool_)
        self.grid = grid
        self.cws_lo, self.cws_hi = (grid.lo, grid.hi)
        self.common_count = int(np.count_nonzero(self.common_mask))
        self._occ_cache: dict[tuple[int, bytes], IntArray] = {}

    # ------------------------------------------------------------------ lookups
    def arm_index(self, name: str) -> int:
        """Index of the arm named ``name``."""
        for a in self.arms:
            if a.name == name:
                return a.index
        raise KeyError(name)

    def common_only(self, elements: IntArray) -> IntArray:
        """The subset of ``elements`` that belongs to the common workspace."""
        if self.derived:
            return elements[self.common_mask[elements]]
        return elements

    # --------------------------------------------------------------- occupancy
    def occupancy(self, arm: int, q: FloatArray) -> IntArray:
        """Common elements occupied by arm ``arm`` standing at ``q`` (sorted flat indices).

        Results are cached per exact configuration (bounded: OCCUPANCY_CACHE entries per arm),
        since standing arms are asked about the same ``q`` again and again.  The returned array
        is read-only.
        """
        key = (arm, np.asarray(q, dtype=np.float64).tobytes())
        hit = self._occ_cache.get(key)
        if hit is not None:
            return hit
        kin = self.arms[arm].kin
        occ = self.common_only(self.grid.occupied(kin.sphere_centres(q), kin.lms.radius))
        occ.setflags(write=False)
        if len(self._occ_cache) >= OCCUPANCY_CACHE * len(self.arms):
            self._occ_cache.pop(next(iter(self._occ_cache)))
        self._occ_cache[key] = occ
        return occ

    def ews_violation(self, arm: int, centres: FloatArray) -> str | None:
        """Why spheres (n, 3) of ``arm`` reach into another arm's EWS, or None if they do not.

        A sphere may cross the bisector towards another base only while it lies wholly inside the
        common workspace box (conservative: partial overlap of the EWS counts as a violation).
        """
        if self.derived:
            return None
        r = self.sphere_radius
        inside = np.all(
            (centres - r >= self.cws_lo - 1e-9) & (centres + r <= self.cws_hi + 1e-9), axis=1
        )
        own = self.arms[arm].base_xy
        for other in self.arms:
            if other.index == arm:
                continue
            n = other.base_xy - own
            dist = float(np.linalg.norm(n))
            n = n / dist
            mid = 0.5 * (own + other.base_xy)
            signed = (centres[:, :2] - mid) @ n  # > 0: on the other arm's side
            bad = (signed > -r) & ~inside
            if np.any(bad):
                p = centres[int(np.flatnonzero(bad)[0])] / MM
                return (
                    f"out of workspace: a link sphere at ({p[0]:.0f}, {p[1]:.0f}, {p[2]:.0f}) mm "
                    f"reaches into the external workspace of {other.name!r}"
                )
        return None

    def check_sweep(self, arm: int, sweep: PathSweep) -> None:
        """Raise :class:`OutOfWorkspace` if any sample of ``sweep`` violates the EWS rule."""
        if self.derived:
            return
        kin = self.arms[arm].kin
        for q in sweep.q:
            why = self.ews_violation(arm, kin.sphere_centres(q))
            if why is not None:
                raise OutOfWorkspace(why)

    def sweep(
        self,
        arm: int,
        q_start: FloatArray,
        X_target: FloatArray | None = None,
        q_target: FloatArray | None = None,
        *,
        joint_line: bool = False,
    ) -> PathSweep:
        """Sweep of arm ``arm`` from ``q_start`` to a target pose or configuration (path model).

        ``joint_line``: a straight line in joint space to ``q_target`` whatever the arm's path
        model (a ``movePTPJointAbs`` target, which controllers move in joint space).
        Raises :class:`PathError` (unreachable, branch flip) or :class:`OutOfWorkspace`.
        """
        a = self.arms[arm]
        if a.path_model == "joint" or (joint_line and q_target is not None):
            if q_target is None:
                if X_target is None:
                    raise ValueError("a target pose or configuration is needed")
                res = a.kin.ik(X_target, q_start)
                if res.q is None:
                    raise PathError(res.reason)
                q_target = res.q
            sw = sweep_joint(a.kin, self.grid, q_start, q_target)
        else:
            if X_target is None:
                if q_target is None:
                    raise ValueError("a target pose or configuration is needed")
                X_target = a.kin.fk(q_target)
            sw = sweep_linear(a.kin, self.grid, q_start, X_target, q_target=q_target)
        self.check_sweep(arm, sw)
        return self._common_part(sw)

    def _common_part(self, sw: PathSweep) -> PathSweep:
        """``sw`` restricted to common elements (a derived workspace's grid holds more)."""
        if not self.derived:
            return sw
        keep = self.common_mask[sw.elements]
        return PathSweep(
            sw.model,
            sw.q,
            sw.s,
            sw.tool_xyz,
            sw.elements[keep],
            sw.first_segment[keep],
            sw.last_segment[keep],
            sw.length,
            sw.segment_chord,
        )

    def rest(self, arm: int, q: FloatArray) -> PathSweep:
        """Sweep of an arm standing at ``q``."""
        sw = sweep_rest(self.arms[arm].kin, self.grid, q)
        return self._common_part(sw)
