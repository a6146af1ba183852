"""Shared fixtures: cell models are built once per session (each takes ~0.3-1.5 s)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cospace.robots.cell import load_cell
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core.cell_model import CellModel

CELLS = Path(__file__).resolve().parents[3] / "deploy" / "cells"
SEED_Q = np.array([0.0, 0.3, -0.3, 0.0, -1.2, 0.0])


@pytest.fixture(scope="session")
def paper_cell() -> CellModel:
    return CellModel(load_cell(CELLS / "paper.toml"))


@pytest.fixture(scope="session")
def three_arm_cell() -> CellModel:
    return CellModel(load_cell(CELLS / "three_arms.toml"))


def q_at(cell: CellModel, arm: str, pose_mm_deg: tuple[float, ...]) -> np.ndarray:
    """IK of a paper-notation pose for ``arm`` (asserts reachable)."""
    kin = cell.arms[cell.arm_index(arm)].kin
    res = kin.ik(tool_pose_mm_deg(*pose_mm_deg), SEED_Q)
    assert res.q is not None, res.reason
    return res.q
