"""The MuJoCo scene of a whole cell: the ground truth for collisions and clearance between arms.

Every arm's MJCF (``robots.load_robot(model).build_mj_spec()``) is attached to one world spec
at its base pose ``X_WB`` (cell file), its names prefixed ``"<arm>/"`` (``"arm1/l_col"``).
The world frame of the scene is the workspace frame W.

Collision filtering: arm ``i``'s geoms get ``contype = 1 << i`` and ``conaffinity`` = every
bit but ``1 << i``, so MuJoCo only pairs geoms of *different* arms (up to 31 arms; a cell has
at most 16).  Geoms of one arm never collide with each other here: self-collision is the
controller's business, not the planner's.

Clearance: every geom gets ``margin = gap = distmax``.  MuJoCo then reports every cross-arm
pair closer than ``distmax`` as a contact with its signed distance ``dist`` (negative =
penetration), while ``gap = margin`` keeps such contacts from producing constraint forces when
the scene is stepped.  One ``mj_kinematics`` + ``mj_collision`` per query then yields both the
collisions (``dist < 0``) and the minimum distance; this measured ~11 µs for the paper cell,
against ~13 µs for a Python loop of ``mj_geomDistance`` over its 41 cross-arm geom pairs, and
it scales in C rather than in Python with the number of arms.

The two bases are welded to the world, and MuJoCo never collides two world-welded bodies, so
base-against-base distance is not measured: it cannot change and the cell file already checks
that bases do not overlap.

Units: m, rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

from robots.cell import CellConfig
from robots.description import load_robot

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

DEFAULT_DISTMAX = 1.0
"""Clearances up to this (m) are measured exactly; beyond it :meth:`CellScene.min_distance`
reports ``inf``.  1 m covers any two arms of the paper's cell, whose bases are 0.5 m apart."""

_ALL_BITS = (1 << 31) - 1  # contype/conaffinity are 32-bit signed ints in MuJoCo
BROADPHASE_PIECES = 6
"""Spheres per capsule in :meth:`CellScene.any_pair_within` (each adds half a piece, at most
~25 mm for the arms' 300 mm links, to the capsule radius)."""


@dataclass(frozen=True)
class Contact:
    """A ground-truth collision: geoms of two different arms overlapping by ``penetration`` m."""

    arm_a: str
    geom_a: str
    arm_b: str
    geom_b: str
    penetration: float
    """Penetration depth (m, positive)."""


def _mat_to_quat(R: FloatArray) -> FloatArray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return quat


def build_cell_spec(cell: CellConfig, distmax: float = DEFAULT_DISTMAX) -> mujoco.MjSpec:
    """The world spec of ``cell``: each arm attached at ``X_WB`` with prefix ``"<arm>/"``."""
    if len(cell.arms) > 31:
        raise ValueError("the scene's collision bitmasks hold at most 31 arms")
    world = mujoco.MjSpec()
    world.modelname = f"cell_{cell.name}"
    world.worldbody.add_light(pos=[0.0, 0.0, 3.0], dir=[0.0, 0.0, -1.0])
    # The floor is visual only: the ground truth is about arms against arms.
    world.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[2.0, 2.0, 0.01],
        contype=0,
        conaffinity=0,
        rgba=[0.8, 0.8, 0.8, 1.0],
    )
    for i, arm in enumerate(cell.arms):
        spec = load_robot(arm.model).build_mj_spec()
        own = 1 << i
        for g in spec.geoms:
            g.contype = own
            g.conaffinity = _ALL_BITS & ~own
            g.margin = distmax
            g.gap = distmax
        X_WB = arm.X_WB
        frame = world.worldbody.add_frame(pos=X_WB[:3, 3], quat=_mat_to_quat(X_WB[:3, :3]))
        frame.attach_body(spec.body("base"), f"{arm.name}/", "")
    return world


class CellScene:
    """Ground-truth MuJoCo scene of a cell: set each arm's ``q``, ask for collisions, clearance.

    ``model`` is the compiled cell (immutable); ``data`` its workspace.  Call :meth:`set_q`
    for the arms that moved, then :meth:`collisions` / :meth:`min_distance`; the kinematics and
    collision pass run lazily once per change.
    """

    def __init__(self, cell: CellConfig, *, distmax: float = DEFAULT_DISTMAX) -> None:
        if distmax <= 0.0:
            raise ValueError("distmax must be positive (m)")
        self.cell = cell
        self.distmax = distmax
        self.spec = build_cell_spec(cell, distmax)
        self.model: mujoco.MjModel = self.spec.compile()
        self.data: mujoco.MjData = mujoco.MjData(self.model)
        self.arm_names: tuple[str, ...] = tuple(a.name for a in cell.arms)
        m = self.model
        self._qadr: dict[str, IntArray] = {}
        geom_arm = np.full(m.ngeom, -1, dtype=np.int64)
        for i, arm in enumerate(self.arm_names):
            prefix = f"{arm}/"
            adr = [
                int(m.jnt_qposadr[j]) for j in range(m.njnt) if m.joint(j).name.startswith(prefix)
            ]
            self._qadr[arm] = np.asarray(adr, dtype=np.int64)
            for g in range(m.ngeom):
                if m.geom(g).name.startswith(prefix):
                    geom_arm[g] = i
        self._geom_arm = geom_arm
        self._geom_name = tuple(str(m.geom(g).name).split("/", 1)[-1] for g in range(m.ngeom))
        self._dirty = True
        self._kinematics_dirty = True
        # broadphase: every cross-arm pair of collision geoms, grouped by pair of arms
        collide = np.flatnonzero((geom_arm >= 0) & (m.geom_contype != 0))
        ga, gb, pair = [], [], []
        self.pairs: tuple[tuple[str, str], ...] = tuple(
            (self.arm_names[i], self.arm_names[j])
            for i in range(len(self.arm_names))
            for j in range(i + 1, len(self.arm_names))
        )
        for p_i, (a, b) in enumerate(self.pairs):
            ia, ib = self.arm_names.index(a), self.arm_names.index(b)
            for g1 in collide[geom_arm[collide] == ia]:
                for g2 in collide[geom_arm[collide] == ib]:
                    ga.append(int(g1))
                    gb.append(int(g2))
                    pair.append(p_i)
        self._bp_a = np.asarray(ga, dtype=np.int64)
        self._bp_b = np.asarray(gb, dtype=np.int64)
        self._bp_pair = np.asarray(pair, dtype=np.int64)
        rb = np.asarray(m.geom_rbound, dtype=np.float64)
        self._bp_r = rb[self._bp_a] + rb[self._bp_b]
        # finer bounds: each capsule as BROADPHASE_PIECES spheres along its axis, each holding
        # its piece (radius + half a piece); other geoms as their bounding sphere
        k = BROADPHASE_PIECES
        half = np.zeros(m.ngeom)
        radius = rb.copy()
        caps = np.asarray(m.geom_type) == int(mujoco.mjtGeom.mjGEOM_CAPSULE)
        half[caps] = np.asarray(m.geom_size)[caps, 1]
        radius[caps] = np.asarray(m.geom_size)[caps, 0] + half[caps] / k
        self._piece_offset = half[:, None] * ((2.0 * np.arange(k) + 1.0) / k - 1.0)  # (ngeom, k)
        self._piece_radius = radius

    def nq(self, arm: str) -> int:
        """Number of joints of ``arm``."""
        return len(self._qadr[arm])

    def set_q(self, arm: str, q: FloatArray) -> None:
        """Put ``arm`` at configuration ``q`` (rad, shape (nq,))."""
        adr = self._qadr[arm]
        if np.shape(q) != adr.shape:
            raise ValueError(f"q for {arm!r} must have shape {adr.shape}, got {np.shape(q)}")
        self.data.qpos[adr] = q
        self._dirty = True
        self._kinematics_dirty = True

    def q(self, arm: str) -> FloatArray:
        """Current configuration of ``arm`` in the scene (rad)."""
        return np.array(self.data.qpos[self._qadr[arm]], dtype=np.float64)

    def _update(self) -> None:
        if self._dirty:
            if self._kinematics_dirty:
                mujoco.mj_kinematics(self.model, self.data)
                self._kinematics_dirty = False
            mujoco.mj_collision(self.model, self.data)
            self._dirty = False

    def any_pair_within(self, limits: FloatArray) -> bool:
        """False only if every pair of arms (:attr:`pairs` order) is provably farther apart than
        its limit in ``limits`` (m): bounding spheres of the geoms first, then of the pieces of
        the capsules that are still candidates.  Kinematics only, no narrow phase."""
        if self._kinematics_dirty:
            mujoco.mj_kinematics(self.model, self.data)
            self._kinematics_dirty = False
        if self._bp_a.size == 0:
            return False
        x = self.data.geom_xpos
        d = x[self._bp_a] - x[self._bp_b]
        lim = limits[self._bp_pair]
        near = np.sqrt(np.einsum("ij,ij->i", d, d)) - self._bp_r <= lim
        if not near.any():
            return False
        ga, gb, lim = self._bp_a[near], self._bp_b[near], lim[near]
        axis = self.data.geom_xmat.reshape(-1, 3, 3)[:, :, 2]  # capsule axes in W
        pa = x[ga, None, :] + self._piece_offset[ga, :, None] * axis[ga, None, :]
        pb = x[gb, None, :] + self._piece_offset[gb, :, None] * axis[gb, None, :]
        diff = pa[:, :, None, :] - pb[:, None, :, :]
        dist = np.sqrt(np.einsum("mabi,mabi->mab", diff, diff)).min(axis=(1, 2))
        return bool(np.any(dist - self._piece_radius[ga] - self._piece_radius[gb] <= lim))

    def _contact_arrays(self) -> tuple[FloatArray, IntArray]:
        self._update()
        n = int(self.data.ncon)
        if n == 0:
            return np.zeros(0), np.zeros((0, 2), dtype=np.int64)
        c = self.data.contact
        return np.asarray(c.dist[:n], dtype=np.float64), np.asarray(c.geom[:n], dtype=np.int64)

    def collisions(self) -> list[Contact]:
        """Every overlapping cross-arm geom pair (the deepest contact of each pair)."""
        dist, geom = self._contact_arrays()
        deepest: dict[tuple[int, int], float] = {}
        for k in np.flatnonzero(dist < 0.0):
            g1, g2 = int(geom[k, 0]), int(geom[k, 1])
            if self._geom_arm[g1] > self._geom_arm[g2]:
                g1, g2 = g2, g1
            depth = -float(dist[k])
            if depth > deepest.get((g1, g2), 0.0):
                deepest[(g1, g2)] = depth
        arms = self.arm_names
        return [
            Contact(
                arms[self._geom_arm[g1]],
                self._geom_name[g1],
                arms[self._geom_arm[g2]],
                self._geom_name[g2],
                depth,
            )
            for (g1, g2), depth in sorted(deepest.items())
        ]

    def min_distance(self) -> float:
        """Smallest signed distance (m) between geoms of different arms; negative = overlap.

        ``inf`` when no two arms come within ``distmax``.
        """
        dist, _ = self._contact_arrays()
        return float(dist.min()) if len(dist) else math.inf

    def pair_distances(self) -> dict[tuple[str, str], float]:
        """Smallest signed distance (m) per pair of arms within ``distmax`` (arms in cell order)."""
        dist, geom = self._contact_arrays()
        out: dict[tuple[str, str], float] = {}
        if len(dist) == 0:
            return out
        if len(self.arm_names) == 2:
            out[(self.arm_names[0], self.arm_names[1])] = float(dist.min())
            return out
        ia = self._geom_arm[geom[:, 0]]
        ib = self._geom_arm[geom[:, 1]]
        lo = np.minimum(ia, ib)
        hi = np.maximum(ia, ib)
        for a, b in sorted(set(zip(lo.tolist(), hi.tolist(), strict=True))):
            sel = (lo == a) & (hi == b)
            out[(self.arm_names[a], self.arm_names[b])] = float(dist[sel].min())
        return out

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised so far in this scene's data, by name (empty when none)."""
        out: dict[str, int] = {}
        for name, w in mujoco.mjtWarning.__members__.items():
            if name == "mjNWARNING":
                continue
            n = int(self.data.warning[int(w)].number)
            if n:
                out[name] = n
        return out
