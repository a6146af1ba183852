"""Small dense linear algebra shared by the planner's and the simulator's IK (no I/O)."""

from __future__ import annotations

import importlib
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def raw_solve() -> Callable[[FloatArray, FloatArray], FloatArray]:
    """``x = A^-1 b`` for one square system, without ``np.linalg.solve``'s per-call overhead.

    Uses the gufunc behind ``np.linalg.solve`` (private, present in NumPy 1.x and 2.x) when it
    exists (~1 µs instead of ~10 µs of argument checks); else ``np.linalg.solve`` itself.  Only
    for well-conditioned systems (damped normal equations of an IK): the raw gufunc does not
    raise on a singular matrix.
    """
    try:
        solve1 = importlib.import_module("numpy.linalg._umath_linalg").solve1
    except (ImportError, AttributeError):  # pragma: no cover - other NumPy builds

        def fallback(a: FloatArray, b: FloatArray) -> FloatArray:
            return np.asarray(np.linalg.solve(a, b), dtype=np.float64)

        return fallback

    def solve(a: FloatArray, b: FloatArray) -> FloatArray:
        return np.asarray(solve1(a, b, signature="dd->d"), dtype=np.float64)

    return solve
