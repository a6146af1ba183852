"""Helpers to turn paper-notation programs (mm, degrees) into planner commands and start states."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import PtpMove
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core.cell_model import CellModel
from cospace.server.harness.lockstep_run import ProgramStep

FloatArray = npt.NDArray[np.float64]

SEED_Q = np.array([0.0, 0.3, -0.3, 0.0, -1.2, 0.0])
"""IK seed for a MOTOMAN-like 6R arm reaching forward and down (rad)."""


def start_configuration(cell: CellModel, arm: str, pose_mm_deg: Sequence[float]) -> FloatArray:
    """Configuration (rad) of ``arm`` at a paper-notation pose; ValueError if unreachable."""
    a = cell.arms[cell.arm_index(arm)]
    for seed in (SEED_Q, a.home_q, np.zeros(a.kin.nq)):
        if seed.shape != (a.kin.nq,):
            continue
        res = a.kin.ik(tool_pose_mm_deg(*pose_mm_deg), seed)
        if res.q is not None:
            return res.q
    raise ValueError(f"{arm}: start pose {pose_mm_deg} is unreachable")


def moves(arm: str, program: Sequence[tuple[str, Sequence[float]]]) -> list[ProgramStep]:
    """Program steps of labelled paper-notation poses (one PtpMove each)."""
    return [
        ProgramStep(PtpMove(f"{arm}-{i}", X_WT=tool_pose_mm_deg(*pose), label=label))
        for i, (label, pose) in enumerate(program)
    ]
