"""Occupancy proofs (server.core.probe): a proof is only given when the exact answer agrees."""

from __future__ import annotations

import numpy as np
import pytest

from cospace.server.core import intsets
from cospace.server.core.cell_model import CellModel
from cospace.server.core.probe import OccupancyProbe, lipschitz


def test_lipschitz_bounds_sphere_speed(paper_cell: CellModel) -> None:
    rng = np.random.default_rng(3)
    for a in paper_cell.arms:
        kin = a.kin
        L = lipschitz(paper_cell, a.index)
        assert np.all(np.isfinite(L)) and np.all(L >= 0)
        for _ in range(50):
            q0 = rng.uniform(kin.q_lower, kin.q_upper)
            dq = rng.normal(0.0, 0.02, kin.nq)
            moved = np.linalg.norm(kin.sphere_centres(q0 + dq) - kin.sphere_centres(q0), axis=1)
            assert np.all(moved <= L @ np.abs(dq) + 1e-12)


@pytest.mark.parametrize("slack", [0, 1, 3])
def test_proofs_agree_with_exact_occupancy(paper_cell: CellModel, slack: int) -> None:
    """Random walks of each arm; the target set is the exact occupancy of a nearby anchor grown
    by ``slack`` elements' worth of sphere radius, so proofs both succeed and fail."""
    rng = np.random.default_rng(10 + slack)
    probe = OccupancyProbe(paper_cell)
    grid = paper_cell.grid
    proved = exact = 0
    for a in paper_cell.arms:
        kin = a.kin
        q = np.array([0.0, 0.3, -0.3, 0.0, -1.2, 0.0])
        for step in range(300):
            q = np.clip(q + rng.normal(0.0, 0.004, kin.nq), kin.q_lower, kin.q_upper)
            if step % 25 == 0:
                centre_q = q.copy()
            target = paper_cell.common_only(
                grid.occupied(kin.sphere_centres(centre_q), kin.lms.radius + slack * grid.size)
            )
            want = paper_cell.occupancy(a.index, q)
            paper_cell._occ_cache.clear()  # exercise the anchored path, not the cache

            def proof(grown: np.ndarray, target: np.ndarray = target) -> bool:
                return bool(intsets.member(grown, target).all())

            got = probe.occupancy_unless(a.index, q, proof)
            if got is None:
                proved += 1
                assert np.all(intsets.member(want, target)), "a proof for an occupancy outside"
            else:
                exact += 1
                np.testing.assert_array_equal(got, want)
    assert exact > 0
    if slack:
        assert proved > 0
