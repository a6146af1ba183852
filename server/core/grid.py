"""The common workspace as a grid of cubic elements and the occupancy of sphere sets (§4.2.2).

Elements are the cubes of a regular grid over an axis-aligned box in W, indexed flat in C
order (x slowest, z fastest).  Each element is modelled by its circumscribed sphere (WCMS,
radius ``sqrt(3)/2 * size``); an element is occupied by a link sphere (LMS) of radius ``r`` when
the distance between the two centres is at most ``r + r_wcms`` (paper Fig. 9).

Occupancy is computed with a precomputed stencil: for each sphere centre only the elements
whose centres can lie within reach of the voxel holding that centre are tested, in numpy, and the
hits are de-duplicated in a scratch mask over the box of voxels the spheres can reach, so the
cost depends on the spheres, never on the size of the grid (a derived common workspace holds up
to ~1 M elements).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cospace.server.core import intsets

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

Radii = float | npt.NDArray[np.float64]
"""One sphere radius for all spheres, or one per sphere (n,), m."""

CLASS_STEP = 0.05
"""Radius classes of spheres with radii of their own (m): one stencil serves the spheres whose
radii round up to the same multiple of this (see :meth:`VoxelGrid.radius_classes`); each
sphere is still tested against its own radius.  Measured on the UR5's fitted spheres (23, 37
to 93 mm; 25 mm voxels; a loaded machine, so ratios only): a 300 mm sweep's occupancy cost
4.3, 2.9 and 2.9 ms with 12.5 mm, 50 mm and 1 m classes (12.2 ms with 5 mm), a standing one
3.7, 2.8 and 2.0 ms: each class costs its own pass of ~20 NumPy calls, which outweighs the
smaller stencils of narrow classes at these sphere counts."""
STENCIL_QUANTUM = 0.001
"""A class's stencil radius is its largest radius rounded up to this (m): a bounded cache."""

SEGMENT_MASK_LIMIT = 1 << 23
"""Largest (element, segment) scratch mask (bytes) of :meth:`VoxelGrid.occupied_segments`;
beyond it the pairs are sorted instead."""
RUNS_MASK_LIMIT = 1 << 21
"""Largest (element, segment) mask of the z-run method: its run ends are counted in int64
arrays (8 bytes per entry, three of them); beyond it the stencil mask is used."""
RUNS_MIN_STENCIL = 600
"""From this many stencil offsets on (reach over voxel size above ~5: 12.5 mm voxels, or the UR
arms' 90 mm spheres at 25 mm), sweeps mark z runs per column instead of testing every offset
(measured: 25 mm HP3J, 341 offsets: 0.9 ms either way; 12.5 mm, 1357: 2.8 against ~7 ms;
UR5 at 25 mm, 925: 5.1 against 18 ms)."""


def _one_radius(radius: Radii) -> float | None:
    """The radius (m) every sphere has, or None when they differ."""
    if isinstance(radius, float | int):
        return float(radius)
    r = np.asarray(radius, dtype=np.float64).reshape(-1)
    if r.size and bool(np.all(r == r[0])):
        return float(r[0])
    return None


@dataclass(frozen=True)
class Stencil:
    """Integer element offsets (k, 3) that can be within ``reach`` (m) of a point in a voxel.

    The squared distance from a point at ``d`` in [0, 1)^3 inside voxel ``b`` to the centre
    of voxel ``b + o`` is ``|o + 1/2 - d|² = |d|² - 2 (o + 1/2)·d + |o + 1/2|²`` (voxel units),
    one matrix product ``[d, |d|², 1] @ distance_matrix`` with ``distance_matrix`` (5, k).
    ``span`` is the largest offset along any axis (voxels).
    """

    reach: float
    offsets: IntArray
    distance_matrix: FloatArray = field(repr=False)
    span: int
    _local: dict[tuple[int, int], IntArray] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )
    """:meth:`local_offsets` per box shape (at most 64 kept)."""

    def local_offsets(self, ey: int, ez: int) -> IntArray:
        """The offsets as flat index steps (k,) in a box of ``ey`` × ``ez`` voxels per x and y
        layer (``offsets @ (ey·ez, ez, 1)``), kept per shape: every occupancy needs them."""
        got = self._local.get((ey, ez))
        if got is None:
            got = self.offsets @ np.array([ey * ez, ez, 1], dtype=np.int64)
            got.setflags(write=False)
            if len(self._local) >= 64:
                self._local.clear()
            self._local[(ey, ez)] = got
        return got


@dataclass(frozen=True)
class _Box:
    """A box of voxels in grid index coordinates (may stick out of the grid): corner, extent."""

    lo: tuple[int, int, int]
    ext: tuple[int, int, int]

    @property
    def count(self) -> int:
        return self.ext[0] * self.ext[1] * self.ext[2]


class VoxelGrid:
    """Regular grid of cubic elements of edge ``size`` (m) whose corner is ``lo`` (3,), in W.

    ``shape`` is the element count per axis.  Flat index ``i = (ix * ny + iy) * nz + iz``.
    """

    def __init__(self, lo: FloatArray, shape: tuple[int, int, int], size: float) -> None:
        if size <= 0:
            raise ValueError("voxel size must be positive")
        self.lo = np.asarray(lo, dtype=np.float64)
        self.shape = (int(shape[0]), int(shape[1]), int(shape[2]))
        self.size = float(size)
        self.count = int(np.prod(self.shape))
        self.hi = self.lo + np.array(self.shape) * self.size
        self.r_wcms = math.sqrt(3.0) / 2.0 * self.size
        """Radius (m) of an element's circumscribed sphere (WCMS)."""
        self._strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1], dtype=np.int64)
        self._first_centre = self.lo + 0.5 * self.size
        self._last_centre = self.hi - 0.5 * self.size
        self._stencils: dict[float, Stencil] = {}
        self._column_cache: dict[float, IntArray] = {}
        self._centres: FloatArray | None = None

    @property
    def centres(self) -> FloatArray:
        """Element centres (count, 3) in W, m, by flat index (built on first use)."""
        if self._centres is None:
            ix, iy, iz = np.meshgrid(*(np.arange(n) for n in self.shape), indexing="ij")
            self._centres = (
                self.lo + (np.stack([ix, iy, iz], axis=-1).reshape(-1, 3) + 0.5) * self.size
            )
        return self._centres

    @classmethod
    def covering(cls, lo: FloatArray, hi: FloatArray, size: float) -> VoxelGrid:
        """Grid of ``size`` elements covering the box ``lo``-``hi`` (m), centred on it."""
        lo = np.asarray(lo, dtype=np.float64)
        hi = np.asarray(hi, dtype=np.float64)
        n = np.maximum(1, np.ceil((hi - lo) / size - 1e-9)).astype(int)
        slack = n * size - (hi - lo)
        return cls(lo - slack / 2.0, (int(n[0]), int(n[1]), int(n[2])), size)

    def stencil(self, radius: float) -> Stencil:
        """Stencil for spheres of ``radius`` (m); cached per radius (at most 64 radii)."""
        key = round(radius, 9)
        st = self._stencils.get(key)
        if st is None:
            reach = radius + self.r_wcms
            k = math.ceil(reach / self.size) + 1
            r = np.arange(-k, k + 1)
            off = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
            # A centre anywhere in voxel 0 is within half a diagonal of its centre.
            keep = np.linalg.norm(off * self.size, axis=1) <= reach + self.r_wcms + 1e-12
            off = off[keep].astype(np.int64)
            sh = off.astype(np.float64) + 0.5
            dm = np.empty((5, len(off)))
            dm[:3] = -2.0 * sh.T
            dm[3] = 1.0
            dm[4] = np.einsum("ij,ij->i", sh, sh)
            st = Stencil(reach, off, dm, int(np.max(np.abs(off))) if off.size else 0)
            if len(self._stencils) < 64:
                self._stencils[key] = st
        return st

    def _hits(
        self,
        centres: FloatArray,
        st: Stencil,
        layers: IntArray | None = None,
        layer_size: int = 0,
        box: _Box | None = None,
    ) -> tuple[BoolArray | None, IntArray, FloatArray, _Box] | None:
        """Stencil distances of spheres to elements, indexed in a local box of voxels.

        Args:
            centres: sphere centres (n, 3) in W, m.
            st: the stencil of the largest reach asked for.
            layers: optional layer (n,) per sphere: its local indices are shifted by
                ``layer * layer_size`` (``layer_size`` 0: the box's element count), so that
                one scratch mask can hold several layers of the box.
            box: the local box to index in (one shared by several stencils,
                :meth:`_shared_box`); default the box of these spheres and this stencil.

        Returns:
            ``(keep, local, dist2, box)``: ``keep`` the spheres within ``st.reach`` of some
            element centre (a mask, or None when all are), ``local`` (n', k) the local flat
            index in ``box`` of every stencil element of every kept sphere and ``dist2`` (n', k)
            its squared centre distance in voxel units (compare with ``(reach / size)²``); None
            when no sphere can touch the grid.
        """
        inv = 1.0 / self.size
        # spheres farther than the reach from every element centre touch nothing (exact test)
        gap = centres - np.minimum(np.maximum(centres, self._first_centre), self._last_centre)
        far = np.einsum("ij,ij->i", gap, gap) > (st.reach + 1e-9) ** 2
        keep: BoolArray | None = None
        if far.any():
            keep = ~far
            if not keep.any():
                return None
            centres = centres[keep]
        rel = (centres - self.lo) * inv  # voxel units
        fb = np.floor(rel)
        base = fb.astype(np.int64)
        s = st.span
        bmin = base.min(axis=0).tolist()
        bmax = base.max(axis=0).tolist()
        aug = np.empty((len(rel), 5))
        d = np.subtract(rel, fb, out=aug[:, :3])  # position inside the voxel, [0, 1)^3
        aug[:, 3] = np.einsum("ij,ij->i", d, d)
        aug[:, 4] = 1.0
        dist2 = aug @ st.distance_matrix
        if box is None:
            box = _Box(
                (bmin[0] - s, bmin[1] - s, bmin[2] - s),
                (
                    bmax[0] - bmin[0] + 2 * s + 1,
                    bmax[1] - bmin[1] + 2 * s + 1,
                    bmax[2] - bmin[2] + 2 * s + 1,
                ),
            )
        ls = np.array([box.ext[1] * box.ext[2], box.ext[2], 1], dtype=np.int64)
        corner = box.lo[0] * box.ext[1] * box.ext[2] + box.lo[1] * box.ext[2] + box.lo[2]
        lb = base @ ls
        lb -= corner
        if layers is not None:
            lay = layers if keep is None else layers[keep]
            lb += lay * (layer_size or box.count)
        local = lb[:, None] + st.local_offsets(box.ext[1], box.ext[2])[None, :]
        return keep, local, dist2, box

    def _to_flat(self, local: IntArray, box: _Box) -> tuple[IntArray, BoolArray | None]:
        """Grid flat indices of sorted local indices of ``box``; mask of those inside the grid
        (None when the box lies inside the grid).  Sorted input gives sorted output."""
        ey, ez = box.ext[1], box.ext[2]
        ix, rem = np.divmod(local, ey * ez)
        iy, iz = np.divmod(rem, ez)
        x0, y0, z0 = box.lo
        nx, ny, nz = self.shape
        inside: BoolArray | None = None
        if x0 < 0 or y0 < 0 or z0 < 0 or x0 + box.ext[0] > nx or y0 + ey > ny or z0 + ez > nz:
            inside = (
                (ix >= -x0)
                & (ix < nx - x0)
                & (iy >= -y0)
                & (iy < ny - y0)
                & (iz >= -z0)
                & (iz < nz - z0)
            )
        flat = ix * (ny * nz)
        flat += iy * nz
        flat += iz
        flat += x0 * ny * nz + y0 * nz + z0
        return flat, inside

    def occupied(self, centres: FloatArray, radius: Radii) -> IntArray:
        """Sorted unique flat indices of elements occupied by spheres (n, 3) of ``radius`` (m):
        one radius for all, or one per sphere (n,).

        The candidates are marked in a scratch mask over the box of voxels the spheres can
        reach (not the whole grid), so the cost depends on the spheres, not on the grid size.
        """
        return self.occupied_two(centres, radius, None)[0]

    def occupied_two(
        self, centres: FloatArray, radius: Radii, radius2: Radii | None
    ) -> tuple[IntArray, IntArray]:
        """:meth:`occupied` of spheres (n, 3) at ``radius`` and at ``radius2 >= radius`` (m;
        each one radius, or one per sphere) from one stencil pass per radius class (the second
        result is empty when ``radius2`` is None)."""
        empty = np.empty(0, dtype=np.int64)
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        if c.size == 0:
            return empty, empty
        r1 = _one_radius(radius)
        r2 = None if radius2 is None else _one_radius(radius2)
        if r1 is None or (radius2 is not None and r2 is None):
            return self._occupied_classes(c, radius, radius2)
        assert r1 is not None
        st = self.stencil(r1 if r2 is None else max(r1, r2))
        got = self._hits(c, st)
        if got is None:
            return empty, empty
        _, local, dist2, box = got
        lim = (r1 + self.r_wcms) / self.size
        first = self._box_elements(local[dist2 <= lim * lim], box)
        if r2 is None:
            return first, empty
        lim2 = (r2 + self.r_wcms) / self.size
        return first, self._box_elements(local[dist2 <= lim2 * lim2], box)

    def radius_classes(self, radii: FloatArray) -> list[tuple[IntArray, float]]:
        """Spheres grouped by radius (``radii`` (n,), m): the radii that round up to the same
        multiple of CLASS_STEP form a class; per class the sphere indices and its stencil radius
        (m), the class's largest radius rounded up to STENCIL_QUANTUM (so that few stencils
        serve every sweep's inflated radii)."""
        r = np.asarray(radii, dtype=np.float64)
        key = np.ceil(r / CLASS_STEP - 1e-9).astype(np.int64)
        out = []
        for k in np.unique(key).tolist():
            idx = np.flatnonzero(key == k)
            out.append(
                (idx, math.ceil(float(r[idx].max()) / STENCIL_QUANTUM - 1e-9) * STENCIL_QUANTUM)
            )
        return out

    def _shared_box(self, c: FloatArray, reach: float) -> tuple[BoolArray, _Box] | None:
        """The spheres (mask over ``c`` (n, 3), W, m) within ``reach`` (m) of some element centre
        and the local box of voxels their stencils of that reach span; None if none is."""
        gap = c - np.minimum(np.maximum(c, self._first_centre), self._last_centre)
        near = np.einsum("ij,ij->i", gap, gap) <= (reach + 1e-9) ** 2
        if not near.any():
            return None
        base = np.floor((c[near] - self.lo) / self.size).astype(np.int64)
        s = math.ceil(reach / self.size) + 1
        bmin = base.min(axis=0).tolist()
        bmax = base.max(axis=0).tolist()
        box = _Box(
            (bmin[0] - s, bmin[1] - s, bmin[2] - s),
            (
                bmax[0] - bmin[0] + 2 * s + 1,
                bmax[1] - bmin[1] + 2 * s + 1,
                bmax[2] - bmin[2] + 2 * s + 1,
            ),
        )
        return near, box

    def _occupied_classes(
        self, c: FloatArray, radius: Radii, radius2: Radii | None
    ) -> tuple[IntArray, IntArray]:
        """:meth:`occupied_two` of spheres with radii of their own: one stencil per radius
        class (:meth:`radius_classes`), the hits marked in one mask over a shared box."""
        n = len(c)
        empty = np.empty(0, dtype=np.int64)
        r1 = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
        r2 = (
            None
            if radius2 is None
            else np.broadcast_to(np.asarray(radius2, dtype=np.float64), (n,))
        )
        big = r1 if r2 is None else np.maximum(r1, r2)
        classes = self.radius_classes(big)
        shared = self._shared_box(c, max(rc for _, rc in classes) + self.r_wcms)
        if shared is None:
            return empty, empty
        _, box = shared
        mask1 = np.zeros(box.count, dtype=np.bool_)
        mask2 = np.zeros(box.count if r2 is not None else 0, dtype=np.bool_)
        for idx, rc in classes:
            got = self._hits(c[idx], self.stencil(rc), box=box)
            if got is None:
                continue
            keep, local, dist2, _ = got
            sel = idx if keep is None else idx[keep]
            lim = (r1[sel] + self.r_wcms) / self.size
            mask1[local[dist2 <= (lim * lim)[:, None]]] = True
            if r2 is not None:
                lim2 = (r2[sel] + self.r_wcms) / self.size
                mask2[local[dist2 <= (lim2 * lim2)[:, None]]] = True
        first = self._mask_elements(mask1, box)
        return first, (empty if r2 is None else self._mask_elements(mask2, box))

    def _box_elements(self, local: IntArray, box: _Box) -> IntArray:
        """Sorted unique grid flat indices of local indices (any order, repeats) of ``box``."""
        mask = np.zeros(box.count, dtype=np.bool_)
        mask[local] = True
        return self._mask_elements(mask, box)

    def _mask_elements(self, mask: BoolArray, box: _Box) -> IntArray:
        """Sorted grid flat indices of the set entries of a mask (box count,) over ``box``."""
        # the part of the box inside the grid, as (ix, iy, iz) in C order: sorted flat indices
        (x0, y0, z0), (ex, ey, ez) = box.lo, box.ext
        nx, ny, nz = self.shape
        cx, cy, cz = max(0, -x0), max(0, -y0), max(0, -z0)
        sub = mask.reshape(ex, ey, ez)[
            cx : min(ex, nx - x0), cy : min(ey, ny - y0), cz : min(ez, nz - z0)
        ]
        ix, iy, iz = np.nonzero(sub)
        flat = ix * (ny * nz)
        flat += iy * nz
        flat += iz + ((x0 + cx) * ny + (y0 + cy)) * nz + (z0 + cz)
        return np.asarray(flat, dtype=np.int64)

    def occupied_labelled(
        self, centres: FloatArray, radii: FloatArray, labels: IntArray
    ) -> tuple[IntArray, IntArray]:
        """Occupancy of many labelled spheres at once.

        Args:
            centres: sphere centres (n, 3) in W, m.
            radii: sphere radii (n,), m.
            labels: a non-negative integer label per sphere (n,), e.g. the path segment it
                belongs to.

        Returns:
            ``(label, flat_index)`` arrays of the unique occupied (label, element) pairs, sorted
            by label then element.
        """
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        r = np.asarray(radii, dtype=np.float64).reshape(-1)
        lab = np.asarray(labels, dtype=np.int64).reshape(-1)
        empty = np.empty(0, dtype=np.int64)
        if c.size == 0:
            return empty, empty
        st = self.stencil(float(np.max(r)))
        got = self._hits(c, st)
        if got is None:
            return empty, empty
        keep, local, dist2, box = got
        lim = (r + self.r_wcms) / self.size
        if keep is not None:
            lab, lim = lab[keep], lim[keep]
        ok = dist2 <= (lim * lim)[:, None]
        n = box.count
        key = intsets.unique((local + (lab * n)[:, None])[ok])
        lab_out, loc = np.divmod(key, n)
        flat, inside = self._to_flat(loc, box)
        if inside is not None:
            return lab_out[inside], flat[inside]
        return lab_out, flat

    def occupied_segments(
        self, centres: FloatArray, segment_radius: FloatArray
    ) -> tuple[IntArray, IntArray, IntArray]:
        """Occupancy of the segments of a sampled motion, element by element.

        Segment ``j`` (0 .. k-2) occupies what the spheres of samples ``j`` and ``j + 1``
        occupy with radius ``segment_radius[j]`` (sphere ``i``: ``segment_radius[j, i]``).
        Each sample's spheres are tested once against the stencil of their radius class, with
        both neighbouring segments' radii.

        Args:
            centres: sphere centres (k, n, 3) of the k >= 2 samples, W, m.
            segment_radius: sphere radius per segment (k - 1,), or per segment and sphere
                (k - 1, n), m.

        Returns:
            ``(elements, first, last)``: the sorted flat indices of every element some segment
            occupies, and per element the first and the last such segment.
        """
        k, n, _ = centres.shape
        segs = k - 1
        empty = np.empty(0, dtype=np.int64)
        r = np.asarray(segment_radius, dtype=np.float64)
        lim = (r + self.r_wcms) / self.size
        lim2 = lim * lim
        sphere_class: IntArray | None = None
        class_stencils: list[Stencil] = []
        if r.ndim == 2 and bool(np.all(r == r[:, :1])):
            r, lim2 = r[:, 0], lim2[:, 0]  # one radius per segment after all
        if r.ndim == 1:
            st = self.stencil(float(np.max(r)))
            before = np.repeat(np.concatenate([[-1.0], lim2]), n)  # segment j - 1 of sample j
            after = np.repeat(np.concatenate([lim2, [-1.0]]), n)  # segment j of sample j
        else:
            pad = np.full((1, n), -1.0)
            before = np.concatenate([pad, lim2]).reshape(-1)
            after = np.concatenate([lim2, pad]).reshape(-1)
            classes = self.radius_classes(r.max(axis=0))
            st = self.stencil(max(rc for _, rc in classes))
            of_sphere = np.empty(n, dtype=np.int64)
            for ci, (idx, rc) in enumerate(classes):
                of_sphere[idx] = ci
                class_stencils.append(self.stencil(rc))
            sphere_class = np.tile(of_sphere, k)
        # layer j + 1 of the scratch mask holds segment j; layers 0 and k are padding that
        # absorbs the (never selected) "segment before the first sample / after the last"
        layers = np.repeat(np.arange(k, dtype=np.int64), n)
        masked = None
        if len(st.offsets) >= RUNS_MIN_STENCIL:
            masked = self._segment_runs(
                centres.reshape(-1, 3),
                st,
                layers,
                before,
                after,
                k + 1,
                sphere_class,
                class_stencils,
            )
        if masked is None:
            masked = self._segment_stencil(centres.reshape(-1, 3), st, layers, before, after, k + 1)
        if masked is not None:
            S, box = masked
            cols = np.flatnonzero(S.any(axis=0))
            sub = S[:, cols]
            first = np.argmax(sub, axis=0).astype(np.int64)
            last = (segs - 1 - np.argmax(sub[::-1], axis=0)).astype(np.int64)
        else:  # long move, fine grid: the pairs of the stencil, sorted
            got = self._hits(centres.reshape(-1, 3), st, layers)
            if got is None:
                return empty, empty, empty
            keep, idx, dist2, box = got
            if keep is not None:
                before, after = before[keep], after[keep]
            B = box.count
            key = intsets.unique(
                np.concatenate([idx[dist2 <= before[:, None]], idx[dist2 <= after[:, None]] + B])
            )
            sg, loc = np.divmod(key - B, B)  # segment-major keys: sort by element, then segment
            key2 = intsets.unique(loc * segs + sg)
            loc, sg = np.divmod(key2, segs)
            start = np.empty(loc.size, dtype=np.bool_)
            start[:1] = True
            np.not_equal(loc[1:], loc[:-1], out=start[1:])
            at = np.flatnonzero(start)
            cols, first = loc[at], sg[at]
            last = sg[np.append(at[1:], loc.size) - 1]
        if cols.size == 0:
            return empty, empty, empty
        flat, inside = self._to_flat(cols, box)
        if inside is not None:
            return flat[inside], first[inside], last[inside]
        return flat, first, last

    def _segment_stencil(
        self,
        c: FloatArray,
        st: Stencil,
        layers: IntArray,
        before: FloatArray,
        after: FloatArray,
        n_layers: int,
    ) -> tuple[BoolArray, _Box] | None:
        """:meth:`_segment_runs` by testing every stencil element of every sphere (cheaper
        for small stencils)."""
        got = self._hits(c, st, layers)
        if got is None:
            return None
        keep, idx, dist2, box = got
        B = box.count
        if B * n_layers > SEGMENT_MASK_LIMIT:
            return None
        if keep is not None:
            before, after = before[keep], after[keep]
        mask = np.zeros(n_layers * B, dtype=np.bool_)
        mask[idx[dist2 <= before[:, None]]] = True
        mask[B:][idx[dist2 <= after[:, None]]] = True  # layer + 1, without shifting the hits
        return mask[B : (n_layers - 1) * B].reshape(n_layers - 2, B), box

    def _segment_runs(
        self,
        c: FloatArray,
        st: Stencil,
        layers: IntArray,
        before: FloatArray,
        after: FloatArray,
        n_layers: int,
        sphere_class: IntArray | None = None,
        class_stencils: list[Stencil] | None = None,
    ) -> tuple[BoolArray, _Box] | None:
        """Segment-major occupancy mask of spheres, column by column of the local box.

        For every sphere (``c`` (n, 3), W, m) and every (x, y) column of its stencil, the
        elements within reach form one run along z, from the half chord of the reach's circle
        in that column: the runs are marked as +1/-1 at their ends and summed along the flat
        index (z fastest), so the cost grows with the stencil's columns, not its volume.
        Sphere ``i`` marks layer ``layers[i]`` for squared reach (voxel units) ``before[i]`` and
        layer ``layers[i] + 1`` for ``after[i]`` (negative: nothing).  ``st`` is the stencil of
        the largest reach; with ``sphere_class``, sphere ``i`` uses the columns of
        ``class_stencils[sphere_class[i]]`` (its radius class).  Returns the mask of layers
        1 .. ``n_layers - 2`` as (layers, box count) and the box, or None when the mask would
        exceed RUNS_MASK_LIMIT (or nothing is in reach).
        """
        inv = 1.0 / self.size
        gap = c - np.minimum(np.maximum(c, self._first_centre), self._last_centre)
        near = np.einsum("ij,ij->i", gap, gap) <= (st.reach + 1e-9) ** 2
        if not near.all():
            if not near.any():
                return None
            c, layers, before, after = c[near], layers[near], before[near], after[near]
            if sphere_class is not None:
                sphere_class = sphere_class[near]
        rel = (c - self.lo) * inv
        fb = np.floor(rel)
        base = fb.astype(np.int64)
        d = rel - fb
        s = st.span
        bmin = base.min(axis=0).tolist()
        bmax = base.max(axis=0).tolist()
        box = _Box(
            (bmin[0] - s, bmin[1] - s, bmin[2] - s),
            (
                bmax[0] - bmin[0] + 2 * s + 1,
                bmax[1] - bmin[1] + 2 * s + 1,
                bmax[2] - bmin[2] + 2 * s + 1,
            ),
        )
        B = box.count
        if B * n_layers > RUNS_MASK_LIMIT:
            return None
        starts: list[IntArray] = []
        ends: list[IntArray] = []
        if sphere_class is None or not class_stencils:
            self._runs(base, d, layers, before, after, self._columns(st), box, starts, ends)
        else:
            for ci, cst in enumerate(class_stencils):
                sel = sphere_class == ci
                if not sel.any():
                    continue
                self._runs(
                    base[sel],
                    d[sel],
                    layers[sel],
                    before[sel],
                    after[sel],
                    self._columns(cst),
                    box,
                    starts,
                    ends,
                )
        size = n_layers * B + 1
        marks = np.bincount(np.concatenate(starts), minlength=size)
        marks -= np.bincount(np.concatenate(ends), minlength=size)
        mask = np.cumsum(marks[: (n_layers - 1) * B]) > 0
        return mask[B:].reshape(n_layers - 2, B), box

    @staticmethod
    def _runs(
        base: IntArray,
        d: FloatArray,
        layers: IntArray,
        before: FloatArray,
        after: FloatArray,
        cols: IntArray,
        box: _Box,
        starts: list[IntArray],
        ends: list[IntArray],
    ) -> None:
        """Append the z-run ends of spheres (voxel ``base`` (n, 3), position ``d`` (n, 3) in
        it) over stencil columns ``cols`` (m, 2) to ``starts`` / ``ends`` (see
        :meth:`_segment_runs`)."""
        B = box.count
        dx = cols[None, :, 0] + 0.5 - d[:, 0, None]
        dy = cols[None, :, 1] + 0.5 - d[:, 1, None]
        q = dx * dx + dy * dy  # (n, m)
        ey, ez = box.ext[1], box.ext[2]
        # local flat index of (column, oz = 0) per sphere and column
        col0 = (
            (base[:, 0, None] + cols[None, :, 0] - box.lo[0]) * ey
            + (base[:, 1, None] + cols[None, :, 1] - box.lo[1])
        ) * ez + (base[:, 2, None] - box.lo[2])
        dz = d[:, 2, None] - 0.5
        for lim2, shift in ((before, 0), (after, 1)):
            h2 = lim2[:, None] - q
            ok = h2 >= 0.0
            h = np.sqrt(np.where(ok, h2, 0.0))
            lo_z = np.ceil(dz - h).astype(np.int64)  # |oz + 0.5 - d_z| <= h
            hi_z = np.floor(dz + h).astype(np.int64)
            ok &= lo_z <= hi_z
            off = col0 + ((layers + shift) * B)[:, None]
            starts.append((off + lo_z)[ok])
            ends.append((off + hi_z)[ok] + 1)

    def _columns(self, st: Stencil) -> IntArray:
        """The distinct (x, y) offsets (m, 2) of a stencil's offsets (cached on the grid)."""
        key = st.reach
        got = self._column_cache.get(key)
        if got is None:
            got = np.unique(st.offsets[:, :2], axis=0).astype(np.int64)
            if len(self._column_cache) < 64:
                self._column_cache[key] = got
        return got

    def mask(self, indices: IntArray) -> BoolArray:
        """Boolean mask (count,) from flat indices."""
        m = np.zeros(self.count, dtype=np.bool_)
        m[indices] = True
        return m

    def contains(self, points: FloatArray) -> BoolArray:
        """Whether each point (n, 3) lies inside the grid box."""
        p = np.asarray(points).reshape(-1, 3)
        return np.asarray(np.all((p >= self.lo) & (p <= self.hi), axis=1))

    def brute_force_occupied(self, centres: FloatArray, radius: Radii) -> IntArray:
        """Reference implementation of :meth:`occupied` over every element (for tests)."""
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(c),))
        d = np.linalg.norm(self.centres[None, :, :] - c[:, None, :], axis=-1)
        hit = np.any(d <= (r + self.r_wcms)[:, None], axis=0)
        return np.flatnonzero(hit).astype(np.int64)
