"""The controller's own MuJoCo IK: FK agrees with Pinocchio, the Jacobian with finite
differences, IK reaches the Table 3 poses within the joint limits."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from cospace.clients.scenarios.table3 import TABLE3
from cospace.robots.cell import CellConfig
from cospace.robots.description import TOOL_FRAME, load_robot
from cospace.robots.frames import tool_pose_mm_deg
from cospace.sim_backend.ik import ArmKinematics

from .conftest import TOOL_DOWN_HOME


@pytest.mark.parametrize("model", ["hp3j", "upj"])
def test_fk_matches_pinocchio(model: str) -> None:
    desc = load_robot(model)
    kin = ArmKinematics(desc)
    pm = desc.build_pin_model()
    pd = pm.createData()
    fid = pm.getFrameId(TOOL_FRAME)
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.uniform(np.maximum(kin.q_min, -3), np.minimum(kin.q_max, 3))
        pin.framesForwardKinematics(pm, pd, q)
        np.testing.assert_allclose(kin.fk(q), pd.oMf[fid].homogeneous, atol=1e-9)


@pytest.mark.parametrize("model", ["hp3j", "upj"])
def test_jacobian_matches_finite_differences(model: str) -> None:
    kin = ArmKinematics(load_robot(model))
    q = np.array([0.1, 0.2, 0.3, 0.4, -0.5, 0.6])
    J = kin.jacobian(q)
    X0 = kin.fk(q)
    h = 1e-7
    for j in range(kin.nq):
        dq = np.zeros(kin.nq)
        dq[j] = h
        X1 = kin.fk(q + dq)
        np.testing.assert_allclose(J[:3, j], (X1[:3, 3] - X0[:3, 3]) / h, atol=1e-5)
        dR = X1[:3, :3] @ X0[:3, :3].T
        w = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
        np.testing.assert_allclose(J[3:, j], w / h, atol=1e-5)


@pytest.mark.parametrize("arm", ["arm1", "arm2"])
def test_ik_reaches_table3_poses_within_limits(paper_cell: CellConfig, arm: str) -> None:
    a = paper_cell.arm(arm)
    kin = ArmKinematics(load_robot(a.model))
    X_BW = np.linalg.inv(a.X_WB)
    q = TOOL_DOWN_HOME
    for _, pose in TABLE3[arm]:
        X_BT = X_BW @ tool_pose_mm_deg(*pose)
        r = kin.solve(X_BT, q, max_iterations=300)
        assert r.converged, pose
        assert kin.within_limits(r.q)
        np.testing.assert_allclose(kin.fk(r.q), X_BT, atol=1e-5)
        q = r.q


def test_ik_reports_out_of_reach_without_raising() -> None:
    kin = ArmKinematics(load_robot("hp3j"))
    X = tool_pose_mm_deg(1500.0, 0.0, 300.0, 0, 0, 0)
    r = kin.solve(X, TOOL_DOWN_HOME, max_iterations=200)
    assert not r.converged
    assert r.position_error > 0.5
    assert kin.within_limits(r.q)
