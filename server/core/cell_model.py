"""The cell as the planner sees it: arms with kinematics, the common workspace grid, the EWS rule.

Built once from a validated :class:`cospace.robots.cell.CellConfig`; immutable afterwards except for
the Pinocchio ``Data`` workspaces inside each :class:`ArmKinematics`.

Partition (paper §4): the common workspace (CWS) is the box of the cell file, cut into elements
of ``voxel_mm``.  Every other point of the cell belongs to the external workspace (EWS) of the
arm whose base is nearest (horizontal distance).  A configuration whose link spheres reach into
*another* arm's EWS is out of workspace: that rule is what makes "collisions happen only in the
CWS" true, so it is enforced on every sample of every path.  With ``common = "derive"`` the CWS is
every element two or more arms can occupy in some configuration (each arm's reachable occupancy
sampled with a proven inflation margin, :mod:`cospace.server.core.reachable`), and there is no
EWS rule (safe by construction).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cospace.robots.cell import CellConfig, box_m
from cospace.robots.description import load_robot
from cospace.robots.frames import MM
from cospace.server.core import intsets
from cospace.server.core.grid import VoxelGrid
from cospace.server.core.kinematics import ArmKinematics
from cospace.server.core.paths import (
    SWEEP_MARGIN,
    PathError,
    PathSweep,
    sweep_joint,
    sweep_linear,
    sweep_rest,
)
from cospace.server.core.reachable import reachable_mask, sphere_bound

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

STANDING_MARGIN = SWEEP_MARGIN
"""Around an arm that ended a motion, the held elements within this much (m) more than its
sphere radius are kept: controllers end a few µm off the modelled pose (their IK tolerance)
and a grazed element can flip over that; every sweep reserved at least this much around its
end pose (``Planner._standing_keep``)."""
OCCUPANCY_CACHE = 64
"""Configurations per arm whose occupancy is kept (oldest dropped first)."""
SWEEP_CACHE = 64
"""Sweeps kept for the whole cell (least recently used dropped first; ~30 kB each)."""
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
        self.sphere_model = config.workspace.sphere_model
        arms: list[ArmInCell] = []
        rng = np.random.default_rng(20130101)
        for i, a in enumerate(config.arms):
            kin = ArmKinematics(load_robot(a.model), a.X_WB, radius, self.sphere_model)
            kin.tracking_margin = config.workspace.tracking_margin_mm * MM
            qs = rng.uniform(kin.q_lower, kin.q_upper, size=(REACH_SAMPLES, kin.nq))
            base = a.X_WB[:3, 3]
            reach = float(np.max(np.linalg.norm(kin.sphere_centres_batch(qs) - base, axis=2)))
            home = a.home_q if a.home_q is not None else np.zeros(kin.nq)
            if home.shape != (kin.nq,):
                raise ValueError(f"arms.{i}.home_q_deg: expected {kin.nq} joint values")
            arms.append(
                ArmInCell(i, a.name, kin, a.path_model, base[:2].copy(), reach * 1.02, home)
            )
        self.arms = tuple(arms)
        self._ews_planes: list[tuple[FloatArray, FloatArray]] = []
        """Per arm: unit normals (others, 2) of the bisectors towards the other bases (in x, y
        of W) and their offsets (others,), m: ``normal · p - offset > 0`` is the other's side."""
        for mine in self.arms:
            normals = []
            offsets = []
            for other in self.arms:
                if other.index == mine.index:
                    continue
                nv = other.base_xy - mine.base_xy
                nv = nv / float(np.linalg.norm(nv))
                normals.append(nv)
                offsets.append(float(0.5 * (mine.base_xy + other.base_xy) @ nv))
            self._ews_planes.append((np.array(normals).reshape(-1, 2), np.array(offsets)))
        size = config.workspace.voxel_mm * MM
        common = config.workspace.common
        self.derived = common == "derive"
        if common == "derive":
            grow = config.workspace.tracking_margin_mm * MM + SWEEP_MARGIN
            bound = [float(np.max(sphere_bound(a.kin) + a.kin.sphere_radii)) + grow for a in arms]
            lo = np.min([a.kin.X_WB[:3, 3] - b for a, b in zip(arms, bound, strict=True)], axis=0)
            hi = np.max([a.kin.X_WB[:3, 3] + b for a, b in zip(arms, bound, strict=True)], axis=0)
            grid = VoxelGrid.covering(lo, hi, size)
            reach_count = np.zeros(grid.count, dtype=np.int64)
            for arm in arms:
                reach_count += reachable_mask(arm.kin, grid, grow)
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
        self._fixed: dict[int, IntArray] = {}
        self._others_fixed: dict[int, IntArray] = {}
        self._sweep_cache: OrderedDict[
            tuple[int, float, bytes, bytes, bytes, bool, bool], PathSweep
        ] = OrderedDict()

    # ------------------------------------------------------------------ lookups
    def arm_index(self, name: str) -> int:
        """Index of the arm named ``name``."""
        for a in self.arms:
            if a.name == name:
                return a.index
        raise KeyError(name)

    def reach_box(self, arm: int) -> tuple[FloatArray, FloatArray]:
        """The box (lo, hi), in W (m), of every tool position ``arm`` can reach: its base
        position plus and minus its tool reach (:attr:`ArmKinematics.tool_reach`).  Every tool
        target the planner accepts for the arm lies inside (``getSoftLimitCartesian``);
        points inside may still be unreachable (IK, joint limits) or out of workspace (EWS)."""
        kin = self.arms[arm].kin
        base = kin.X_WB[:3, 3]
        return base - kin.tool_reach, base + kin.tool_reach

    def outside_reach(self, arm: int, p: FloatArray) -> str | None:
        """Why tool position ``p`` (3,), W, m, is beyond ``arm``'s reach box, or None."""
        lo, hi = self.reach_box(arm)
        if bool(((p >= lo) & (p <= hi)).all()):
            return None
        where = ", ".join(f"{p[i]:.6g}" for i in range(3))
        box = ", ".join(
            f"{axis} {lo[i]:.3f} to {hi[i]:.3f}" for i, axis in enumerate(("x", "y", "z"))
        )
        return (
            f"unreachable: target ({where}) m is beyond the reach of {self.arms[arm].name}: its "
            f"tool stays within {box} m of W (getSoftLimitCartesian)"
        )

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
        occ = self.common_only(self.grid.occupied(kin.sphere_centres(q), kin.radius_arg))
        occ.setflags(write=False)
        if len(self._occ_cache) >= OCCUPANCY_CACHE * len(self.arms):
            self._occ_cache.pop(next(iter(self._occ_cache)))
        self._occ_cache[key] = occ
        return occ

    def standing_shell(
        self, arm: int, q: FloatArray, centres: FloatArray | None = None
    ) -> IntArray:
        """Common elements within STANDING_MARGIN more than the sphere radius of arm ``arm``
        standing at ``q`` (``centres``: its sphere centres, W, m, when known): the most an arm
        that ends a motion there keeps reserved (see ``Planner._standing_keep``)."""
        kin = self.arms[arm].kin
        c = kin.sphere_centres(q) if centres is None else centres
        return self.common_only(self.grid.occupied(c, kin.radius_arg + STANDING_MARGIN))

    def _ews_bad(self, arm: int, centres: FloatArray) -> BoolArray:
        """Mask (others, n): sphere ``i`` (of ``centres`` (n, 3), W, m) reaches into the EWS of
        the ``o``-th other arm (in cell order)."""
        radii = self.arms[arm].kin.radius_arg
        r: float | FloatArray = radii
        rc: float | FloatArray = radii
        if not isinstance(radii, float):
            n = len(radii)
            if len(centres) % n:
                raise ValueError(f"centres: {len(centres)} rows for {n} link spheres per sample")
            r = np.tile(radii, len(centres) // n)  # the samples of a sweep, flattened
            rc = r[:, None]
        inside = ((centres - rc >= self.cws_lo - 1e-9) & (centres + rc <= self.cws_hi + 1e-9)).all(
            axis=1
        )
        normals, offsets = self._ews_planes[arm]
        signed = centres[:, :2] @ normals.T - offsets  # (n, others); > 0: the other's side
        return np.asarray(np.greater(signed.T, -r) & ~inside)

    def cached_occupancy(self, arm: int, q: FloatArray) -> IntArray | None:
        """:meth:`occupancy` of ``arm`` at ``q`` if it is cached, else None (nothing computed)."""
        return self._occ_cache.get((arm, np.asarray(q, dtype=np.float64).tobytes()))

    def ews_violation(self, arm: int, centres: FloatArray) -> str | None:
        """Why spheres (n, 3) of ``arm`` reach into another arm's EWS, or None if they do not.

        A sphere may cross the bisector towards another base only while it lies wholly inside the
        common workspace box (conservative: partial overlap of the EWS counts as a violation).
        """
        if self.derived or len(self.arms) < 2:
            return None
        bad = self._ews_bad(arm, centres)
        hit = np.flatnonzero(bad.any(axis=1))
        if hit.size == 0:
            return None
        o = int(hit[0])
        other = [a for a in self.arms if a.index != arm][o]
        p = centres[int(np.flatnonzero(bad[o])[0])] / MM
        return (
            f"out of workspace: a link sphere at ({p[0]:.0f}, {p[1]:.0f}, {p[2]:.0f}) mm "
            f"reaches into the external workspace of {other.name!r}"
        )

    def check_sweep(self, arm: int, sweep: PathSweep) -> None:
        """Raise :class:`OutOfWorkspace` if any sample of ``sweep`` violates the EWS rule."""
        if self.derived or len(self.arms) < 2:
            return
        centres = sweep.centres
        if centres is None:
            centres = self.arms[arm].kin.sphere_centres_batch(sweep.q)
        k, n, _ = centres.shape
        bad = self._ews_bad(arm, centres.reshape(-1, 3)).reshape(-1, k, n).any(axis=(0, 2))
        first = np.flatnonzero(bad)
        if first.size:
            why = self.ews_violation(arm, centres[int(first[0])])
            assert why is not None
            raise OutOfWorkspace(why)

    def clear_sweep_cache(self) -> None:
        """Forget every cached sweep (benchmarks of cold admission)."""
        self._sweep_cache.clear()

    def clear_occupancy_cache(self) -> None:
        """Forget every cached occupancy (benchmarks)."""
        self._occ_cache.clear()

    def clear_caches(self) -> None:
        """Forget every cached sweep and occupancy: what a *cold* admission starts from (the
        stencils and each arm's fixed occupancy, computed once per cell, are kept)."""
        self.clear_sweep_cache()
        self.clear_occupancy_cache()

    def sweep(
        self,
        arm: int,
        q_start: FloatArray,
        X_target: FloatArray | None = None,
        q_target: FloatArray | None = None,
        *,
        joint_line: bool = False,
        refine_ends: bool = False,
    ) -> PathSweep:
        """Sweep of arm ``arm`` from ``q_start`` to a target pose or configuration (path model).

        ``joint_line``: a straight line in joint space to ``q_target`` whatever the arm's path
        model (a ``movePTPJointAbs`` target, which controllers move in joint space).
        ``refine_ends``: extra samples near both ends, so that leaving a tight spot (an arm
        right beside another's reservation) is not taken for touching it (step-asides).
        Raises :class:`PathError` (unreachable, branch flip) or :class:`OutOfWorkspace`.
        Successful sweeps are cached per exact (arm, start, target, ``joint_line``) for a cyclic
        program's next round (at most SWEEP_CACHE, least recently used first out): a sweep
        depends on nothing else (and the arm's tracking margin), and its arrays are read-only.
        """
        key = (
            arm,
            self.arms[arm].kin.tracking_margin,
            np.asarray(q_start, dtype=np.float64).tobytes(),
            b"" if X_target is None else np.asarray(X_target, dtype=np.float64).tobytes(),
            b"" if q_target is None else np.asarray(q_target, dtype=np.float64).tobytes(),
            joint_line,
            refine_ends,
        )
        hit = self._sweep_cache.get(key)
        if hit is not None:
            self._sweep_cache.move_to_end(key)
            return hit
        sw = self._sweep(arm, q_start, X_target, q_target, joint_line, refine_ends)
        for arr in (sw.q, sw.s, sw.tool_xyz, sw.elements, sw.first_segment, sw.last_segment):
            arr.setflags(write=False)
        sw.segment_chord.setflags(write=False)
        if sw.centres is not None:
            sw.centres.setflags(write=False)
        self._sweep_cache[key] = sw
        if len(self._sweep_cache) > SWEEP_CACHE:
            self._sweep_cache.popitem(last=False)
        return sw

    def _sweep(
        self,
        arm: int,
        q_start: FloatArray,
        X_target: FloatArray | None,
        q_target: FloatArray | None,
        joint_line: bool = False,
        refine_ends: bool = False,
    ) -> PathSweep:
        a = self.arms[arm]
        if a.path_model == "joint" or (joint_line and q_target is not None):
            if q_target is None:
                if X_target is None:
                    raise ValueError("a target pose or configuration is needed")
                res = a.kin.ik(X_target, q_start)
                if res.q is None:
                    raise PathError(res.reason)
                q_target = res.q
            sw = sweep_joint(a.kin, self.grid, q_start, q_target, refine_ends)
        else:
            if X_target is None:
                if q_target is None:
                    raise ValueError("a target pose or configuration is needed")
                X_target = a.kin.fk(q_target)
            sw = sweep_linear(
                a.kin, self.grid, q_start, X_target, q_target=q_target, refine_ends=refine_ends
            )
        self.check_sweep(arm, sw)
        common = self._common_part(sw)
        self.check_clear_of_fixed(arm, common)
        return common

    def fixed_occupancy(self, arm: int) -> IntArray:
        """Common elements arm ``arm`` occupies in *every* configuration (read-only, sorted).

        The elements of the link spheres no joint moves (the base, and spheres on the first
        joint's axis): found as the spheres whose centres (W) agree over the home pose, the
        zero pose and random configurations within the limits.  Cached per arm.
        """
        hit = self._fixed.get(arm)
        if hit is not None:
            return hit
        kin = self.arms[arm].kin
        rng = np.random.default_rng(7)
        lo = np.maximum(kin.q_lower, -np.pi)
        hi = np.minimum(kin.q_upper, np.pi)
        qs = [self.arms[arm].home_q, np.clip(np.zeros(kin.nq), lo, hi)]
        qs += [rng.uniform(lo, hi) for _ in range(12)]
        centres = np.stack([np.asarray(kin.sphere_centres(q), dtype=np.float64) for q in qs])
        still = np.all(np.abs(centres - centres[0]) < 1e-9, axis=(0, 2))
        if np.any(still):
            occ = self.common_only(self.grid.occupied(centres[0][still], kin.sphere_radii[still]))
        else:
            occ = np.empty(0, dtype=np.int64)
        occ.setflags(write=False)
        self._fixed[arm] = occ
        return occ

    def others_fixed_occupancy(self, arm: int) -> IntArray:
        """Common elements some arm other than ``arm`` occupies in every configuration: the
        union of their :meth:`fixed_occupancy` (flat indices, sorted, read-only; cached per arm,
        a constant of the cell), so that a sweep is checked against all of them at once."""
        hit = self._others_fixed.get(arm)
        if hit is not None:
            return hit
        occ = np.empty(0, dtype=np.int64)
        for other in self.arms:
            if other.index != arm:
                occ = intsets.union(occ, self.fixed_occupancy(other.index))
        occ.setflags(write=False)
        self._others_fixed[arm] = occ
        return occ

    def check_clear_of_fixed(self, arm: int, sweep: PathSweep) -> None:
        """Raise :class:`OutOfWorkspace` if ``sweep`` needs elements another arm can never free.

        Such a motion could never be released: no step-aside moves another arm's base.
        """
        others = self.others_fixed_occupancy(arm)
        if not (others.size and intsets.intersects(sweep.elements, others)):
            return
        for other in self.arms:  # name the first arm whose fixed elements the path needs
            if other.index == arm:
                continue
            fixed = self.fixed_occupancy(other.index)
            if fixed.size and intsets.intersects(sweep.elements, fixed):
                raise OutOfWorkspace(
                    f"the path needs elements {other.name}'s base always occupies "
                    "(no step-aside can free them)"
                )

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
