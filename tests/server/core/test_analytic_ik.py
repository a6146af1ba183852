"""Closed-form IK of the spherical-wrist arms (server.core.analytic_ik): every solution reaches
the pose, the true one is among them, UR arms are recognised as unfit, and following a line
gives the samples damped least squares gives (within its tolerance)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from cospace.clients.scenarios.table3 import TABLE3
from cospace.robots.description import TOOL_FRAME, load_robot
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core.analytic_ik import SphericalWristIk
from cospace.server.core.cell_model import CellModel
from cospace.server.core.paths import _follow_iterative, _LinearConfigAt

SEED = np.array([0.0, 0.3, -0.3, 0.0, -1.2, 0.0])


@pytest.mark.parametrize("model", ["hp3j", "upj"])
def test_solutions_reach_the_pose_and_contain_the_true_one(model: str) -> None:
    m = load_robot(model).build_pin_model()
    d = m.createData()
    fid = m.getFrameId(TOOL_FRAME)
    ik = SphericalWristIk.from_model(m, fid)
    assert ik is not None
    rng = np.random.default_rng(8)
    qs = rng.uniform(m.lowerPositionLimit, m.upperPositionLimit, size=(200, 6))
    qs[:10, 4] = 0.0  # wrist singular: joint 4 takes the seed's value
    R = np.empty((len(qs), 3, 3))
    p = np.empty((len(qs), 3))
    for i, q in enumerate(qs):
        pin.forwardKinematics(m, d, q)
        f = pin.updateFramePlacement(m, d, fid)
        R[i], p[i] = f.rotation, f.translation
    sol, ok = ik.solutions(R, p, qs)
    for i in range(len(qs)):
        nearest = np.inf
        for j in np.flatnonzero(ok[i]):
            pin.forwardKinematics(m, d, sol[i, j])
            f = pin.updateFramePlacement(m, d, fid)
            assert np.linalg.norm(f.translation - p[i]) < 1e-9
            assert np.linalg.norm(pin.log3(f.rotation.T @ R[i])) < 1e-9
            dq = sol[i, j] - qs[i]
            nearest = min(nearest, float(np.abs(dq - 2 * np.pi * np.round(dq / 2 / np.pi)).max()))
        assert nearest < 1e-6


@pytest.mark.parametrize("model", ["ur3", "ur5"])
def test_offset_wrist_has_no_closed_form(model: str) -> None:
    m = load_robot(model).build_pin_model()
    assert SphericalWristIk.from_model(m, m.getFrameId(TOOL_FRAME)) is None


@pytest.mark.parametrize("name", ["arm1", "arm2"])
def test_following_a_line_matches_damped_least_squares(paper_cell: CellModel, name: str) -> None:
    arm = paper_cell.arm_index(name)
    kin = paper_cell.arms[arm].kin
    poses = [tool_pose_mm_deg(*pose) for _, pose in TABLE3[name]]
    q0 = kin.ik(poses[0], SEED).q
    assert q0 is not None
    for X1 in poses[1:]:
        cfg = _LinearConfigAt(kin, kin.fk(q0), X1)
        s = np.linspace(0.0, 1.0, 13)
        R, p = cfg.poses(s[1:])
        got = kin.ik_follow(R, p, q0)
        assert got is not None and got[1].all()
        dls = np.stack(_follow_iterative(cfg, q0, s))[1:]
        assert float(np.abs(got[0] - dls).max()) < 1e-3
        for qi, Ri, pi in zip(got[0], R, p, strict=True):
            X = kin.fk(qi)
            assert np.linalg.norm(X[:3, 3] - pi) < 1e-9
            assert np.linalg.norm(pin.log3(X[:3, :3].T @ Ri)) < 1e-9
        q0 = got[0][-1]
