"""cospace.robots.urdf_arms: locating example-robot-data, STL reading, capsule fitting (m, rad)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cospace.robots.urdf_arms import (
    GRIPPER_OFFSET,
    fit_capsule,
    read_stl_vertices,
    ur_description,
    ur_description_dir,
    ur_urdf_path,
)


def _capsule_distance(points: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    seg = p1 - p0
    t = np.clip(((points - p0) @ seg) / max(float(seg @ seg), 1e-30), 0.0, 1.0)
    return np.asarray(np.linalg.norm(points - (p0 + t[:, None] * seg), axis=1))


def test_data_is_read_in_place_from_the_installed_package() -> None:
    d = ur_description_dir()
    assert "site-packages" in d.parts or "dist-packages" in d.parts
    assert d.name == "ur_description"
    for name in ("ur3", "ur5"):
        assert ur_urdf_path(name).is_file()
        assert ur_urdf_path(name).name == f"{name}_joint_limited_robot.urdf"
        assert ur_description(name).source == str(ur_urdf_path(name))


def test_read_stl_vertices_binary() -> None:
    v = read_stl_vertices(ur_description_dir() / "meshes/ur5/collision/forearm.stl")
    assert v.ndim == 2 and v.shape[1] == 3 and len(v) > 100
    # the UR5 forearm: 392.25 mm from elbow to wrist 1 along z, housings included
    assert 0.40 < v[:, 2].max() - v[:, 2].min() < 0.52


def test_read_stl_vertices_ascii(tmp_path: Path) -> None:
    path = tmp_path / "tri.stl"
    path.write_text(
        "solid t\n facet normal 0 0 1\n  outer loop\n   vertex 0 0 0\n   vertex 1 0 0\n"
        "   vertex 0 1 0\n  endloop\n endfacet\nendsolid t\n"
    )
    np.testing.assert_allclose(read_stl_vertices(path), [[0, 0, 0], [0, 1, 0], [1, 0, 0]])


def test_fit_capsule_of_a_cylinder_is_tight() -> None:
    rng = np.random.default_rng(0)
    ang = rng.uniform(0, 2 * np.pi, 2000)
    z = rng.uniform(-0.2, 0.3, 2000)
    pts = np.column_stack([0.1 + 0.04 * np.cos(ang), -0.02 + 0.04 * np.sin(ang), z])
    c = fit_capsule("link", pts)
    assert c.frame == "link"
    assert c.radius == pytest.approx(0.04, abs=2e-4)
    # axis along z through (0.1, -0.02); flat ends need the segment to reach the end caps' rims
    for p in (c.p0, c.p1):
        assert p[0] == pytest.approx(0.1, abs=1e-3) and p[1] == pytest.approx(-0.02, abs=1e-3)
    assert c.length == pytest.approx(0.5, abs=2e-3)
    assert _capsule_distance(pts, np.array(c.p0), np.array(c.p1)).max() <= c.radius


def test_fit_capsule_of_a_ball_is_a_sphere() -> None:
    rng = np.random.default_rng(1)
    v = rng.normal(size=(3000, 3))
    pts = 0.05 * v / np.linalg.norm(v, axis=1, keepdims=True) + [0.0, 0.0, 0.1]
    c = fit_capsule("b", pts)
    assert c.length < 5e-3
    assert c.radius == pytest.approx(0.05, abs=2e-3)
    assert _capsule_distance(pts, np.array(c.p0), np.array(c.p1)).max() <= c.radius


def test_fit_capsule_of_a_tilted_box_contains_it() -> None:
    rng = np.random.default_rng(2)
    pts = rng.uniform([-0.03, -0.05, -0.2], [0.03, 0.05, 0.2], size=(3000, 3))
    a = 0.4
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    pts = pts @ R.T
    c = fit_capsule("box", pts)
    assert _capsule_distance(pts, np.array(c.p0), np.array(c.p1)).max() <= c.radius
    assert c.radius < 0.062  # half-diagonal of the 60 x 100 mm cross-section is 58.3 mm
    axis = (np.array(c.p1) - np.array(c.p0)) / c.length
    assert abs(axis @ R[:, 2]) > 0.99


@pytest.mark.parametrize("name", ["ur3", "ur5"])
def test_gripper_capsule_and_speeds(name: str) -> None:
    desc = ur_description(name)
    gripper = desc.capsules[-1]
    assert gripper.frame == "wrist_3_link"
    assert gripper.length == pytest.approx(GRIPPER_OFFSET)
    assert desc.capsules[0].frame == "base_link"
    assert desc.max_joint_speed is not None and len(desc.max_joint_speed) == 6
