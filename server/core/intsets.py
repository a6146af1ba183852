"""Sets of element indices as sorted, duplicate-free ``int64`` arrays, by sorting only.

NumPy 2.4's ``np.unique`` (and ``union1d`` / ``intersect1d`` / ``setdiff1d``, which call it)
hashes before it sorts: ~300 µs for 4000 indices against ~20 µs for ``np.sort`` plus a
neighbour comparison (measured; see ``docs/design.md``, "Speed").  The planner's hot paths
(occupancy, sweeps, reservations, release from feedback) use these helpers instead.  Every
function returns a new sorted unique ``int64`` array; inputs called ``a``/``b`` must already be
sorted and unique where the docstring says so.  Only the default (unstable, SIMD) sort is used:
the stable kind is a radix sort, ~10x slower at these sizes.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

IntArray = npt.NDArray[np.int64]

EMPTY: IntArray = np.empty(0, dtype=np.int64)
EMPTY.setflags(write=False)


def unique(values: npt.ArrayLike) -> IntArray:
    """Sorted unique ``int64`` values of any integer array."""
    s = np.sort(np.asarray(values, dtype=np.int64).reshape(-1))
    if s.size < 2:
        return s
    keep = np.empty(s.size, dtype=np.bool_)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def union(a: IntArray, b: IntArray) -> IntArray:
    """``a ∪ b`` (any integer arrays; the result is sorted and unique)."""
    if b.size == 0:
        return unique(a)
    if a.size == 0:
        return unique(b)
    return unique(np.concatenate((a, b)))


def member(values: IntArray, s: IntArray) -> npt.NDArray[np.bool_]:
    """Mask over ``values`` (any order): the value is in the sorted set ``s``."""
    if s.size == 0 or values.size == 0:
        return np.zeros(values.shape, dtype=np.bool_)
    i = np.searchsorted(s, values)
    i[i == s.size] = 0
    return np.asarray(s[i] == values)


def intersect(a: IntArray, b: IntArray) -> IntArray:
    """``a ∩ b`` of two sorted unique arrays."""
    if a.size == 0 or b.size == 0:
        return EMPTY.copy()
    if a.size > b.size:
        a, b = b, a
    return np.asarray(a[member(a, b)], dtype=np.int64)


def difference(a: IntArray, b: IntArray) -> IntArray:
    """``a \\ b`` of two sorted unique arrays."""
    if a.size == 0 or b.size == 0:
        return np.asarray(a, dtype=np.int64).copy()
    return np.asarray(a[~member(a, b)], dtype=np.int64)


def intersects(a: IntArray, b: IntArray) -> bool:
    """True when the sorted unique arrays ``a`` and ``b`` share an element."""
    if a.size == 0 or b.size == 0:
        return False
    if a.size > b.size:
        a, b = b, a
    return bool(np.any(member(a, b)))
