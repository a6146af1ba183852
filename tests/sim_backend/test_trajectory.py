"""The controller's path generator: trapezoid/triangle profiles (paper §6), lines, slerp."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cospace.robots.cell import TimingConfig
from cospace.robots.frames import MM, rpy_to_matrix, tool_pose_mm_deg
from cospace.sim_backend.trajectory import (
    JointLine,
    ToolLine,
    TrapezoidProfile,
    rotation_exp,
    rotation_log,
)

PAPER_TIMING = TimingConfig(max_speed_mm_s=100.0, accel_time_s=1.0)


@pytest.mark.parametrize(
    ("length_mm", "duration_s", "triangular"),
    # 100 mm is the boundary: exactly reaches 100 mm/s, either shape gives 2 s
    [(286.0, 3.86, False), (51.0, 1.428, True), (100.0, 2.0, None), (0.0, 0.0, None)],
)
def test_paper_durations(length_mm: float, duration_s: float, triangular: bool | None) -> None:
    p = TrapezoidProfile.for_tool(length_mm * MM, PAPER_TIMING)
    assert p.duration == pytest.approx(duration_s, abs=1e-3)
    if triangular is not None:
        assert p.triangular == triangular
    assert p.accel == pytest.approx(0.1)  # 100 mm/s reached in 1 s


def test_table3_c11_to_c12_is_286_mm() -> None:
    a = tool_pose_mm_deg(300.0, -250.0, 330.0, 0, 0, 0)
    b = tool_pose_mm_deg(350.0, 0.0, 200.0, 0, 0, 0)
    line = ToolLine(a, b)
    assert line.length == pytest.approx(0.2862, abs=1e-4)
    profile = line.profile(PAPER_TIMING)
    assert profile is not None
    assert profile.duration == pytest.approx(3.862, abs=1e-3)


@pytest.mark.parametrize("length", [0.02, 0.1, 0.5])
def test_profile_kinematics(length: float) -> None:
    p = TrapezoidProfile.for_tool(length, PAPER_TIMING)
    dt = 1e-3
    t = np.arange(0.0, p.duration + 2 * dt, dt)
    s = np.array([p.s(x) for x in t])
    v = np.diff(s) / dt
    a = np.diff(v) / dt
    assert s[0] == 0.0
    assert s[-1] == pytest.approx(length)
    assert np.all(v >= -1e-12)
    assert v.max() <= 0.1 + 1e-9
    assert np.abs(a).max() <= 0.1 * 1.01 + 1e-6
    np.testing.assert_allclose(p.u_array(t), s / length, atol=1e-12)


def test_joint_line_profile_uses_slower_of_chord_and_joint_speeds() -> None:
    line = JointLine(np.zeros(2), np.array([1.0, 0.1]))
    fast = line.profile(PAPER_TIMING, chord_length=0.1, max_joint_speed=(10.0, 10.0))
    slow = line.profile(PAPER_TIMING, chord_length=0.1, max_joint_speed=(0.2, 10.0))
    assert fast is not None and slow is not None
    assert fast.duration == pytest.approx(2.0)
    # joint 0: 1 rad at 0.2 rad/s with 1 s acceleration time: 1 / 0.2 + 1 = 6 s
    assert slow.duration == pytest.approx(6.0)
    assert line.profile(PAPER_TIMING, 0.0, None) is None


def test_slerp_endpoints_and_midpoint() -> None:
    a = tool_pose_mm_deg(300, 0, 300, 0, 0, 0)
    b = tool_pose_mm_deg(400, 0, 300, 0, 0, 90)
    line = ToolLine(a, b)
    assert line.angle == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(line.pose(0.0), a, atol=1e-12)
    np.testing.assert_allclose(line.pose(1.0), b, atol=1e-12)
    mid = line.pose(0.5)
    np.testing.assert_allclose(mid[:3, 3], [0.35, 0.0, 0.3])
    np.testing.assert_allclose(mid, tool_pose_mm_deg(350, 0, 300, 0, 0, 45), atol=1e-12)
    P, R = line.poses(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(R[1], mid[:3, :3], atol=1e-12)
    np.testing.assert_allclose(P[2], b[:3, 3])


def test_rotation_profile_governs_pure_reorientation() -> None:
    a = tool_pose_mm_deg(300, 0, 300, 0, 0, 0)
    b = tool_pose_mm_deg(300, 0, 300, 0, 0, 90)
    profile = ToolLine(a, b).profile(PAPER_TIMING)
    assert profile is not None
    assert profile.length == pytest.approx(math.pi / 2)
    assert profile.duration > 0.0


@pytest.mark.parametrize("rpy", [(0.1, 0.2, 0.3), (math.pi - 1e-7, 0.0, 0.0), (0.0, 0.0, 0.0)])
def test_rotation_log_exp_roundtrip(rpy: tuple[float, float, float]) -> None:
    R = rpy_to_matrix(*rpy)
    np.testing.assert_allclose(rotation_exp(rotation_log(R)), R, atol=1e-6)
