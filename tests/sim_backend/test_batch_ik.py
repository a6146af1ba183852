"""The controller's batched kinematics (sim_backend.batch_ik) against MuJoCo, and batched line
tracking against the sample-by-sample solve."""

from __future__ import annotations

import numpy as np
import pytest

from cospace.protocol.commands import PtpMove
from cospace.robots.cell import CellConfig
from cospace.robots.description import load_robot
from cospace.sim_backend.batch_ik import BatchChain
from cospace.sim_backend.controller import (
    PATH_ORIENTATION_TOLERANCE,
    PATH_POSITION_TOLERANCE,
    EmulatedController,
)
from cospace.sim_backend.ik import ArmKinematics
from cospace.sim_backend.trajectory import rotation_log

from .conftest import FloatArray, table3_pose


@pytest.mark.parametrize("model", ["hp3j", "upj", "ur3", "ur5"])
def test_site_pose_and_jacobian_match_mujoco(model: str) -> None:
    kin = ArmKinematics(load_robot(model))
    chain = BatchChain.from_model(kin.model, kin.site_id)
    assert chain is not None
    rng = np.random.default_rng(4)
    lo = np.where(np.isfinite(kin.q_min), kin.q_min, -np.pi)
    hi = np.where(np.isfinite(kin.q_max), kin.q_max, np.pi)
    qs = rng.uniform(lo, hi, size=(12, kin.nq))
    p, R, J = chain.site(qs)
    for i, q in enumerate(qs):
        X = kin.fk(q)
        np.testing.assert_allclose(p[i], X[:3, 3], atol=1e-12)
        np.testing.assert_allclose(R[i], X[:3, :3], atol=1e-12)
        np.testing.assert_allclose(J[i], kin.jacobian(q), atol=1e-12)


def _plan_both(
    paper_cell: CellConfig, q0: dict[str, FloatArray], arm: str, label: str
) -> tuple[FloatArray, FloatArray]:
    out = []
    for batch in (True, False):
        ctrl = EmulatedController(
            next(a for a in paper_cell.arms if a.name == arm), paper_cell.timing, q0[arm]
        )
        if not batch:
            ctrl._batch_chain = None
        ex = ctrl._plan(PtpMove(label, X_WT=table3_pose(arm, label)), 0.0)
        out.append(ex.samples)
    return out[0], out[1]


@pytest.mark.parametrize(("arm", "label"), [("arm1", "C12"), ("arm2", "C22"), ("arm1", "C13")])
def test_batched_line_meets_the_same_tolerances(
    paper_cell: CellConfig, q_c11: dict[str, FloatArray], arm: str, label: str
) -> None:
    """Both solves put the tool on the same target poses within the path tolerances."""
    fast, slow = _plan_both(paper_cell, q_c11, arm, label)
    assert fast.shape == slow.shape and len(fast) > 50
    assert float(np.abs(fast - slow).max()) < 1e-3  # one branch
    kin = ArmKinematics(load_robot(next(a.model for a in paper_cell.arms if a.name == arm)))
    for qf, qs in zip(fast, slow, strict=True):
        Xf, Xs = kin.fk(qf), kin.fk(qs)
        assert np.linalg.norm(Xf[:3, 3] - Xs[:3, 3]) < 2 * PATH_POSITION_TOLERANCE
        rot = np.linalg.norm(rotation_log(Xf[:3, :3] @ Xs[:3, :3].T))
        assert rot < 2 * PATH_ORIENTATION_TOLERANCE
