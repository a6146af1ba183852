"""Sorted index sets (vs NumPy's set routines) and batched serial-chain FK (vs Pinocchio)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cospace.robots.description import load_robot
from cospace.server.core import intsets
from cospace.server.core.kinematics import ArmKinematics

ints = st.lists(st.integers(0, 60), max_size=40)


@given(ints, ints)
@settings(max_examples=200, deadline=None)
def test_set_operations_match_numpy(a_list: list[int], b_list: list[int]) -> None:
    a = np.unique(np.array(a_list, dtype=np.int64))
    b = np.unique(np.array(b_list, dtype=np.int64))
    raw = np.array(a_list + b_list, dtype=np.int64)
    np.testing.assert_array_equal(intsets.unique(raw), np.unique(raw))
    np.testing.assert_array_equal(intsets.union(a, b), np.union1d(a, b))
    np.testing.assert_array_equal(intsets.intersect(a, b), np.intersect1d(a, b))
    np.testing.assert_array_equal(intsets.difference(a, b), np.setdiff1d(a, b))
    np.testing.assert_array_equal(intsets.member(raw, b), np.isin(raw, b))
    assert intsets.intersects(a, b) == bool(np.intersect1d(a, b).size)
    for out in (intsets.unique(raw), intsets.union(a, b), intsets.intersect(a, b)):
        assert out.dtype == np.int64


@pytest.mark.parametrize("model", ["hp3j", "upj", "ur3", "ur5"])
def test_batched_geometry_matches_pinocchio(model: str) -> None:
    robot = load_robot(model)
    X_WB = np.eye(4)
    X_WB[:3, :3] = pin.rpy.rpyToMatrix(0.1, -0.2, 0.7)
    X_WB[:3, 3] = [0.3, -0.2, 0.05]
    kin = ArmKinematics(robot, X_WB, 0.09)
    assert kin.chain is not None
    rng = np.random.default_rng(5)
    qs = rng.uniform(kin.q_lower, kin.q_upper, size=(9, kin.nq))
    centres, tool, det = kin.path_geometry(qs)
    np.testing.assert_allclose(kin.sphere_centres_batch(qs), centres, atol=1e-12)
    for i, q in enumerate(qs):
        np.testing.assert_allclose(centres[i], kin.sphere_centres(q), atol=1e-12)
        np.testing.assert_allclose(tool[i], kin.fk(q)[:3, 3], atol=1e-12)
        J = pin.computeFrameJacobian(
            kin.model, kin.data, q, kin.tool_frame_id, pin.ReferenceFrame.LOCAL
        )
        assert det[i] == pytest.approx(float(np.linalg.det(J)), rel=1e-9, abs=1e-15)
        assert kin.jacobian_det(q) == pytest.approx(det[i], rel=1e-9, abs=1e-15)
