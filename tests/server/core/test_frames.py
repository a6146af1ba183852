"""Frames: roll-pitch-yaw round trips and the tool-down convention of typed tool poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cospace.robots.frames import (
    DEG,
    MM,
    R_TOOL_DOWN,
    matrix_to_rpy,
    rot_x,
    rot_y,
    rot_z,
    rotation_angle,
    rpy_to_matrix,
    tool_pose,
    tool_pose_mm_deg,
    tool_pose_to_mm_deg,
)

angle = st.floats(-math.pi, math.pi, allow_nan=False)
pitch_angle = st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3, allow_nan=False)
mm = st.floats(-2000.0, 2000.0, allow_nan=False)
deg = st.floats(-179.0, 179.0, allow_nan=False)
pitch_deg = st.floats(-89.0, 89.0, allow_nan=False)


def _is_rotation(R: np.ndarray) -> bool:
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0))


def test_elementary_rotations() -> None:
    np.testing.assert_allclose(rot_z(math.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(rot_x(math.pi / 2) @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(rot_y(math.pi / 2) @ [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], atol=1e-15)


def test_fixed_axes_order() -> None:
    """Fixed X, then Y, then Z: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = 0.3, -0.4, 1.1
    np.testing.assert_allclose(rpy_to_matrix(r, p, y), rot_z(y) @ rot_y(p) @ rot_x(r))


@given(angle, pitch_angle, angle)
@settings(max_examples=200)
def test_rpy_round_trip(roll: float, pitch: float, yaw: float) -> None:
    R = rpy_to_matrix(roll, pitch, yaw)
    assert _is_rotation(R)
    np.testing.assert_allclose(rpy_to_matrix(*matrix_to_rpy(R)), R, atol=1e-9)
    r2, p2, y2 = matrix_to_rpy(R)
    assert p2 == pytest.approx(pitch, abs=1e-9)
    # angles agree modulo 2 pi
    assert math.cos(r2 - roll) == pytest.approx(1.0, abs=1e-9)
    assert math.cos(y2 - yaw) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_rpy_gimbal_lock(pitch: float) -> None:
    R = rpy_to_matrix(0.4, pitch, -0.7)
    np.testing.assert_allclose(rpy_to_matrix(*matrix_to_rpy(R)), R, atol=1e-9)


def test_tool_down_at_zero() -> None:
    """At (0, 0, 0) the tool approach axis z_T points to -z of W and x_T along +x of W."""
    X = tool_pose_mm_deg(300.0, -250.0, 330.0, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(X[:3, 2], [0.0, 0.0, -1.0])
    np.testing.assert_allclose(X[:3, 0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(X[:3, :3], R_TOOL_DOWN)
    np.testing.assert_allclose(X[:3, 3], [0.300, -0.250, 0.330])
    np.testing.assert_allclose(X[3], [0.0, 0.0, 0.0, 1.0])


def test_tool_rpy_is_about_w_axes() -> None:
    """Yaw turns the tool about z of W (approach stays down); roll 180 deg points it up."""
    X = tool_pose_mm_deg(0.0, 0.0, 0.0, 0.0, 0.0, 90.0)
    np.testing.assert_allclose(X[:3, 2], [0.0, 0.0, -1.0], atol=1e-15)
    np.testing.assert_allclose(X[:3, 0], [0.0, 1.0, 0.0], atol=1e-15)
    X = tool_pose_mm_deg(0.0, 0.0, 0.0, 180.0, 0.0, 0.0)
    np.testing.assert_allclose(X[:3, 2], [0.0, 0.0, 1.0], atol=1e-15)
    X = tool_pose_mm_deg(0.0, 0.0, 0.0, 0.0, 90.0, 0.0)  # pitch tips the approach towards -x
    np.testing.assert_allclose(X[:3, 2], [-1.0, 0.0, 0.0], atol=1e-15)


def test_units() -> None:
    assert MM == 1e-3
    assert pytest.approx(math.pi) == 180.0 * DEG
    np.testing.assert_allclose(
        tool_pose_mm_deg(100.0, 200.0, 300.0, 10.0, 20.0, 30.0),
        tool_pose(np.array([0.1, 0.2, 0.3]), np.radians([10.0, 20.0, 30.0])),
    )


@given(mm, mm, mm, deg, pitch_deg, deg)
@settings(max_examples=200)
def test_tool_pose_round_trip(x: float, y: float, z: float, r: float, p: float, w: float) -> None:
    X = tool_pose_mm_deg(x, y, z, r, p, w)
    assert _is_rotation(X[:3, :3])
    back = tool_pose_to_mm_deg(X)
    np.testing.assert_allclose(back[:3], (x, y, z), atol=1e-9)
    np.testing.assert_allclose(tool_pose_mm_deg(*back), X, atol=1e-9)
    assert back[4] == pytest.approx(p, abs=1e-7)


def test_rotation_angle() -> None:
    assert rotation_angle(np.eye(3)) == pytest.approx(0.0)
    assert rotation_angle(rot_z(0.7)) == pytest.approx(0.7)
    assert rotation_angle(rpy_to_matrix(math.pi, 0.0, 0.0)) == pytest.approx(math.pi)
