"""The MuJoCo scene of a whole cell: the ground truth for collisions and clearance between arms.

Every arm's MJCF (``cospace.robots.load_robot(model).build_mj_spec()``) is attached to one world
spec at its base pose ``X_WB`` (cell file), its names prefixed ``"<arm>/"`` (``"arm1/l_col"``).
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

from cospace.robots.cell import CellConfig
from cospace.robots.description import load_robot

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

DEFAULT_DISTMAX = 1.0
"""Clearances up to this (m) are measured exactly; beyond it :meth:`CellScene.min_distance`
reports ``inf``.  1 m covers any two arms of the paper's cell, whose bases are 0.5 m apart."""

_ALL_BITS = (1 << 31) - 1  # contype/conaffinity are 32-bit signed ints in MuJoCo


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
        self._qslice: dict[str, slice | None] = {}
        for arm, qadr in self._qadr.items():
            n = int(qadr.size)
            first = int(qadr[0]) if n else 0
            contiguous = n > 0 and bool(np.array_equal(qadr, np.arange(first, first + n)))
            self._qslice[arm] = slice(first, first + n) if contiguous else None
        self._geom_arm = geom_arm
        self._geom_name = tuple(str(m.geom(g).name).split("/", 1)[-1] for g in range(m.ngeom))
        self._qpos: FloatArray = self.data.qpos  # a view of the data's buffer, fixed
        self._only_pair = (
            (self.arm_names[0], self.arm_names[1]) if len(self.arm_names) == 2 else None
        )
        """The one pair of arms of a two-arm cell (None otherwise)."""
        self._dirty = True

    def nq(self, arm: str) -> int:
        """Number of joints of ``arm``."""
        return len(self._qadr[arm])

    def set_q(self, arm: str, q: FloatArray) -> None:
        """Put ``arm`` at configuration ``q`` (rad, shape (nq,))."""
        adr = self._qadr[arm]
        shape = q.shape if isinstance(q, np.ndarray) else np.shape(q)
        if shape != adr.shape:
            raise ValueError(f"q for {arm!r} must have shape {adr.shape}, got {shape}")
        sl = self._qslice[arm]
        if sl is not None:
            self._qpos[sl] = q
        else:
            self._qpos[adr] = q
        self._dirty = True

    def q(self, arm: str) -> FloatArray:
        """Current configuration of ``arm`` in the scene (rad)."""
        return np.array(self.data.qpos[self._qadr[arm]], dtype=np.float64)

    def _update(self) -> None:
        if self._dirty:
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_collision(self.model, self.data)
            self._dirty = False

    def _contact_arrays(self) -> tuple[FloatArray, IntArray]:
        self._update()
        n = int(self.data.ncon)
        if n == 0:
            return np.zeros(0), np.zeros((0, 2), dtype=np.int64)
        c = self.data.contact
        return np.asarray(c.dist[:n], dtype=np.float64), np.asarray(c.geom[:n], dtype=np.int64)

    def ground_truth(self) -> tuple[list[Contact], dict[tuple[str, str], float]]:
        """:meth:`collisions` and :meth:`pair_distances` from one read of the contacts (the
        geom pairs are read only when needed: a contact, or more than two arms)."""
        if self._dirty:
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_collision(self.model, self.data)
            self._dirty = False
        n = int(self.data.ncon)
        if n == 0:
            return [], {}
        c = self.data.contact
        dist = c.dist[:n]
        d_min = float(dist.min())
        if d_min >= 0.0 and self._only_pair is not None:
            return [], {self._only_pair: d_min}
        dist = np.array(dist, dtype=np.float64)
        geom = np.array(c.geom[:n], dtype=np.int64)
        contacts = self._collisions(dist, geom) if d_min < 0.0 else []
        return contacts, self._pair_distances(dist, geom)

    def collisions(self) -> list[Contact]:
        """Every overlapping cross-arm geom pair (the deepest contact of each pair)."""
        return self._collisions(*self._contact_arrays())

    def _collisions(self, dist: FloatArray, geom: IntArray) -> list[Contact]:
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
        return self._pair_distances(*self._contact_arrays())

    def _pair_distances(self, dist: FloatArray, geom: IntArray) -> dict[tuple[str, str], float]:
        out: dict[tuple[str, str], float] = {}
        if len(dist) == 0:
            return out
        if len(self.arm_names) == 2:
            out[(self.arm_names[0], self.arm_names[1])] = float(dist.min())
            return out
        ia = self._geom_arm[geom[:, 0]]
        ib = self._geom_arm[geom[:, 1]]
        key = np.minimum(ia, ib) * len(self.arm_names) + np.maximum(ia, ib)
        order = np.argsort(key)
        ks = key[order]
        starts = np.flatnonzero(np.concatenate(([True], ks[1:] != ks[:-1])))
        mins = np.minimum.reduceat(dist[order], starts)
        na = len(self.arm_names)
        for k, d in zip(ks[starts].tolist(), mins.tolist(), strict=True):
            out[(self.arm_names[k // na], self.arm_names[k % na])] = float(d)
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
