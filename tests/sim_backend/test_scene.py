"""The ground-truth MuJoCo scene: loads and steps without warnings, collides only different
arms, measures clearance like mj_geomDistance does."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest

from cospace.robots.cell import CellConfig
from cospace.sim_backend.scene import CellScene

from .conftest import TOOL_DOWN_HOME, FloatArray, q_at, table3_pose


def test_scene_loads_and_steps_without_warnings(paper_cell: CellConfig) -> None:
    scene = CellScene(paper_cell)
    assert scene.model.nq == 12
    assert {scene.nq(a) for a in scene.arm_names} == {6}
    for arm in scene.arm_names:
        scene.set_q(arm, TOOL_DOWN_HOME)
    mujoco.mj_forward(scene.model, scene.data)
    for _ in range(500):
        mujoco.mj_step(scene.model, scene.data)
    assert scene.warnings() == {}
    assert np.all(np.isfinite(scene.data.qpos))


def test_names_are_prefixed_and_bases_placed(paper_cell: CellConfig) -> None:
    scene = CellScene(paper_cell)
    m = scene.model
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "arm2/l_col") >= 0
    mujoco.mj_kinematics(m, scene.data)
    for arm in paper_cell.arms:
        bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{arm.name}/base")
        np.testing.assert_allclose(scene.data.xpos[bid], arm.X_WB[:3, 3])


def test_only_geoms_of_different_arms_can_collide(paper_cell: CellConfig) -> None:
    scene = CellScene(paper_cell)
    m = scene.model
    arm_of = [str(m.geom(g).name).split("/")[0] for g in range(m.ngeom)]
    for g1, g2 in itertools.combinations(range(m.ngeom), 2):
        if "/" not in m.geom(g1).name or "/" not in m.geom(g2).name:
            continue
        can = bool(m.geom_contype[g1] & m.geom_conaffinity[g2]) or bool(
            m.geom_contype[g2] & m.geom_conaffinity[g1]
        )
        assert can == (arm_of[g1] != arm_of[g2])
    # A folded arm touching itself is no collision.
    scene.set_q("arm1", np.array([0.0, 1.5, 4.4, 0.0, 2.0, 0.0]))
    assert all(c.arm_a != c.arm_b for c in scene.collisions())


def _brute_force_min_distance(scene: CellScene) -> float:
    m, d = scene.model, scene.data
    mujoco.mj_kinematics(m, d)
    names = [str(m.geom(g).name) for g in range(m.ngeom)]
    best = np.inf
    for g1, g2 in itertools.combinations(range(m.ngeom), 2):
        a1, a2 = names[g1].split("/")[0], names[g2].split("/")[0]
        if "/" not in names[g1] or "/" not in names[g2] or a1 == a2:
            continue
        if names[g1].endswith("base_col") and names[g2].endswith("base_col"):
            continue  # both welded to the world: MuJoCo never pairs them
        best = min(best, mujoco.mj_geomDistance(m, d, g1, g2, scene.distmax, None))
    return float(best)


def test_min_distance_matches_geom_distance(
    paper_cell: CellConfig, q_c11: dict[str, FloatArray]
) -> None:
    scene = CellScene(paper_cell)
    rng = np.random.default_rng(7)
    for _ in range(30):
        for arm in scene.arm_names:
            scene.set_q(arm, q_c11[arm] + rng.normal(0.0, 0.6, 6))
        assert scene.min_distance() == pytest.approx(_brute_force_min_distance(scene), abs=1e-9)


def test_overlap_is_reported_with_depth(paper_cell: CellConfig) -> None:
    scene = CellScene(paper_cell)  # both tools at (350, 0, 200) mm: C12 and C22
    scene.set_q("arm1", q_at(paper_cell, "arm1", table3_pose("arm1", "C12")))
    scene.set_q("arm2", q_at(paper_cell, "arm2", table3_pose("arm2", "C22")))
    contacts = scene.collisions()
    assert contacts
    assert all(c.penetration > 0.0 for c in contacts)
    assert scene.min_distance() == pytest.approx(-max(c.penetration for c in contacts))
    assert scene.pair_distances()[("arm1", "arm2")] < 0.0


def test_ground_truth_is_collisions_and_pair_distances(paper_cell: CellConfig) -> None:
    """The one-read query equals the two separate ones, touching or apart, 2 and 3 arms."""
    from pathlib import Path

    from cospace.robots.cell import load_cell

    three = Path(__file__).resolve().parents[2] / "deploy" / "cells" / "three_arms.toml"
    cells = [paper_cell, load_cell(three)]
    rng = np.random.default_rng(11)
    for cell in cells:
        scene = CellScene(cell)
        for _ in range(20):
            for arm in scene.arm_names:
                scene.set_q(arm, rng.normal(0.0, 0.8, 6))
            contacts, distances = scene.ground_truth()
            assert contacts == scene.collisions()
            assert distances == scene.pair_distances()
