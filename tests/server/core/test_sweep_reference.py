"""The faster admission against plain reference computations (issue 19, item 4).

A sweep's chords are now handed on from the refiner, its inflated radii computed in one pass,
the segment mask's second layer marked through a view, and a path checked against the union of
the other arms' fixed elements at once.  These tests recompute each of them the plain way on
random sweeps and ask for exactly the same elements, first and last segments, chords and radii
(the figures of ``cospace bench table4`` rest on them), and for the same refusals.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cospace.deploy import PAPER_CELL
from cospace.robots.cell import load_cell
from cospace.server.core import intsets
from cospace.server.core.cell_model import CellModel, OutOfWorkspace
from cospace.server.core.grid import VoxelGrid
from cospace.server.core.paths import (
    SWEEP_MARGIN,
    PathError,
    PathSweep,
    sweep_joint,
    sweep_linear,
)

FloatArray = np.ndarray


def _reference_chords(centres: FloatArray) -> FloatArray:
    """Largest sphere-centre step (k-1,), m, between neighbouring samples (k, n, 3)."""
    d = centres[1:] - centres[:-1]
    return np.asarray(np.sqrt(np.einsum("kni,kni->kn", d, d).max(axis=1)))


def _reference_radius(radius: float, chord: float) -> float:
    """The segment radius as it was computed before: one segment at a time (m)."""
    inflate = 0.5 * chord * 1.1 + SWEEP_MARGIN
    return radius + math.ceil(inflate * 1e4) / 1e4


def _reference_segments(
    grid: VoxelGrid, centres: FloatArray, seg_r: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``occupied_segments`` the plain way: segment ``j`` is the union of :meth:`occupied` of
    samples ``j`` and ``j + 1`` at its radius; per element its first and last segment."""
    first: dict[int, int] = {}
    last: dict[int, int] = {}
    for j in range(len(centres) - 1):
        r = seg_r[j] if seg_r.ndim == 2 else float(seg_r[j])
        occ = intsets.union(grid.occupied(centres[j], r), grid.occupied(centres[j + 1], r))
        for e in occ.tolist():
            first.setdefault(e, j)
            last[e] = j
    el = np.array(sorted(first), dtype=np.int64)
    return (
        el,
        np.array([first[e] for e in el.tolist()], dtype=np.int64),
        np.array([last[e] for e in el.tolist()], dtype=np.int64),
    )


def _random_sweeps(cell: CellModel, seed: int, count: int) -> list[tuple[int, PathSweep]]:
    rng = np.random.default_rng(seed)
    out: list[tuple[int, PathSweep]] = []
    for _ in range(20 * count):
        if len(out) >= count:
            break
        a = cell.arms[int(rng.integers(len(cell.arms)))]
        kin = a.kin
        q0 = np.clip(a.home_q + rng.uniform(-0.7, 0.7, kin.nq), kin.q_lower, kin.q_upper)
        q1 = np.clip(q0 + rng.uniform(-0.5, 0.5, kin.nq), kin.q_lower, kin.q_upper)
        joint = bool(rng.random() < 0.3)
        try:  # the whole grid's sweep, with its centres (a derived cell's keeps fewer)
            if joint:
                sw = sweep_joint(kin, cell.grid, q0, q1)
            else:
                sw = sweep_linear(kin, cell.grid, q0, kin.fk(q1), refine_ends=rng.random() < 0.3)
        except PathError:
            continue
        out.append((a.index, sw))
    assert len(out) >= count // 2
    return out


@pytest.mark.parametrize("name", [str(PAPER_CELL), "ur_pair"])
def test_sweeps_equal_the_reference(name: str) -> None:
    """Random linear and joint sweeps (uniform spheres on the paper cell, fitted ones on the UR
    pair): the chords, radii and occupancy are those of the plain computation, exactly."""
    cell = CellModel(load_cell(name))
    for arm, sw in _random_sweeps(cell, 19, 16):
        kin = cell.arms[arm].kin
        assert sw.centres is not None
        centres = np.asarray(sw.centres)
        if sw.segments == 0:
            continue
        chord = _reference_chords(centres)
        np.testing.assert_array_equal(sw.segment_chord, chord)
        if kin.lms.uniform:
            r0 = kin.lms.radius + kin.tracking_margin
            seg_r = np.array([_reference_radius(r0, c) for c in chord.tolist()])
        else:
            r0v = kin.sphere_radii + kin.tracking_margin
            seg_r = (
                r0v[None, :]
                + np.array([_reference_radius(0.0, c) for c in chord.tolist()])[:, None]
            )
        el, first, last = cell.grid.occupied_segments(centres, seg_r)
        np.testing.assert_array_equal(sw.elements, el)
        np.testing.assert_array_equal(sw.first_segment, first)
        np.testing.assert_array_equal(sw.last_segment, last)
        if name != "ur_pair" or sw.segments <= 12:  # the plain union is slow on long UR sweeps
            ref = _reference_segments(cell.grid, centres, seg_r)
            for got, want in zip((el, first, last), ref, strict=True):
                np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("name", ["four_arms", "three_arms"])
def test_fixed_check_equals_arm_by_arm(name: str) -> None:
    """The union of the other arms' fixed elements is what checking them one by one finds."""
    cell = CellModel(load_cell(name))
    for a in cell.arms:
        want = np.empty(0, dtype=np.int64)
        for o in cell.arms:
            if o.index != a.index:
                want = intsets.union(want, cell.fixed_occupancy(o.index))
        np.testing.assert_array_equal(cell.others_fixed_occupancy(a.index), want)
        for o in cell.arms:  # a "path" over another arm's base is refused, naming that arm
            fixed = cell.fixed_occupancy(o.index)
            if o.index == a.index or fixed.size == 0:
                continue
            sw = cell.rest(a.index, a.home_q)
            probe = PathSweep(
                sw.model,
                sw.q,
                sw.s,
                sw.tool_xyz,
                fixed,
                np.zeros(fixed.size, dtype=np.int64),
                np.zeros(fixed.size, dtype=np.int64),
                0.0,
                sw.segment_chord,
            )
            with pytest.raises(OutOfWorkspace, match=o.name):
                cell.check_clear_of_fixed(a.index, probe)
