"""Bin picking (paper §2, application 1): both arms pick parts from one shared bin.

A vision system reports the parts lying in the bin, in the middle of the cell (inside the
common workspace); each arm picks the parts reported to it and puts them in order on its own
side, on a grid of place positions.  The reports are random (seeded, one stream per arm), so
neither the timing nor the poses of the arms' motions are known in advance: "the recognizing
timing, positions and postures of objects are different" (paper §2).  The parts are cylinders
standing upright, so a tool-down grasp (yaw 0) fits any of them.  One task ``pick-N`` per part.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass

from cospace.clients.apps.common import (
    OPEN,
    AppReport,
    Endpoint,
    PoseMmDeg,
    TaskPlan,
    down,
    move,
    pick_and_place,
    rest_pose,
    run_plan,
    run_single_session,
    side_of,
)
from cospace.clients.client import Client

APP = "bin"
BIN_X_MM = (265.0, 345.0)
"""x range of the bin's usable floor (mm): the middle of the cell."""
BIN_Y_MM = (-45.0, 45.0)
"""y range of the bin (mm), both arms reach all of it."""
BIN_Z_MM = (160.0, 200.0)
"""Height range of the tool when gripping a part (mm): parts lie at different heights."""
PLACE_Y_MM = 270.0
"""|y| of the place grid on each arm's own side (mm)."""
PLACE_X_MM = (270.0, 330.0, 390.0, 450.0)
"""x of the place grid columns (mm)."""
PLACE_ROW_DY_MM = 50.0
"""Spacing (mm) of the place grid's rows, going away from the middle."""
PLACE_Z_MM = 180.0
"""Height of the tool when putting a part down (mm)."""


@dataclass(frozen=True)
class Detection:
    """A part as vision reports it: ``number`` (from 1) and its grasp pose (mm, deg)."""

    number: int
    pose: PoseMmDeg


def detections(arm: str, *, seed: int, count: int) -> list[Detection]:
    """``count`` parts reported to ``arm`` (seeded: the same for a seed and arm)."""
    rng = random.Random(f"bin-vision:{seed}:{arm}")
    out = []
    for n in range(1, count + 1):
        x = rng.uniform(*BIN_X_MM)
        y = rng.uniform(*BIN_Y_MM)
        z = rng.uniform(*BIN_Z_MM)
        out.append(Detection(n, down(round(x, 1), round(y, 1), round(z, 1))))
    return out


def place_pose(arm: str, k: int) -> PoseMmDeg:
    """The ``k``-th (from 0) place position on ``arm``'s side; the grid wraps after 8."""
    k %= 2 * len(PLACE_X_MM)
    row, col = divmod(k, len(PLACE_X_MM))
    y = side_of(arm) * (PLACE_Y_MM + row * PLACE_ROW_DY_MM)
    return down(PLACE_X_MM[col], y, PLACE_Z_MM)


def plan(arm: str, *, seed: int, count: int = 4) -> list[TaskPlan]:
    """The tasks of ``arm``: open the gripper, one ``pick-N`` per detected part, rest."""
    plans = [TaskPlan("open", (OPEN,))]
    for k, det in enumerate(detections(arm, seed=seed, count=count)):
        steps = pick_and_place(det.pose, place_pose(arm, k), f"part {det.number}")
        plans.append(TaskPlan(f"pick-{det.number}", tuple(steps)))
    plans.append(TaskPlan("rest", (move(rest_pose(arm), "rest"),)))
    return plans


async def run(
    client: Client, *, seed: int = 0, count: int = 4, task_timeout: float | None = None
) -> AppReport:
    """Pick ``count`` parts reported for ``client``'s arm (an application session)."""
    arm = client.arm or ""
    report = await run_plan(
        client, plan(arm, seed=seed, count=count), app=APP, task_timeout=task_timeout
    )
    for det in detections(arm, seed=seed, count=count):
        x, y, z = det.pose[:3]
        report.details.append(f"part {det.number} at ({x:.0f}, {y:.0f}, {z:.0f}) mm")
    return report


async def main(
    endpoint: Endpoint,
    *,
    seed: int = 0,
    count: int = 4,
    task_timeout: float | None = None,
    say: Callable[[str], None] | None = None,
) -> AppReport:
    """Connect as ``endpoint.arm``'s application and pick ``count`` parts (CLI entry)."""
    return await run_single_session(
        endpoint, APP, run, seed=seed, count=count, task_timeout=task_timeout, say=say
    )
