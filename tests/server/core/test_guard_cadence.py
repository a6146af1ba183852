"""The guard's measured cadence (``_Cadence`` in ``server/core/methods/guarded.py``): the bound
is the longest gap between guard runs over the last ``GAP_WINDOW_S``, never below the nominal
tick period — the same as the plain maximum over the window at every run, kept in O(1)."""

from __future__ import annotations

import itertools
import random

from cospace.server.core.methods.guarded import GAP_WINDOW_S, _Cadence


def test_the_bound_is_the_longest_gap_of_the_window() -> None:
    rng = random.Random(7)
    nominal = 0.01
    cad = _Cadence(nominal)
    runs: list[float] = []
    t = 0.0
    for _ in range(5000):
        t += nominal * rng.choice([1.0, 1.0, 1.02, 1.3, 2.5]) * (1 + rng.random() * 0.05)
        if rng.random() < 0.002:
            t += rng.uniform(0.05, 0.5)  # a loop stall
        cad.evaluated(t)
        runs.append(t)
        gaps = [
            (b, b - a)
            for a, b in itertools.pairwise(runs)
            if b - a > nominal * (1 + 1e-6) and b >= t - GAP_WINDOW_S
        ]
        expected = max([nominal, *(g for _, g in gaps)])
        assert cad.bound(t) == expected
    assert cad.late > 0 and cad.longest >= 0.05


def test_no_gap_keeps_the_nominal_period() -> None:
    cad = _Cadence(0.01)
    for k in range(100):
        cad.evaluated(k * 0.01)
    assert cad.bound(1.0) == 0.01 and cad.late == 0
