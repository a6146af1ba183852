"""Candy serving (paper Fig. 1): two arms serve candies that users order, into one box.

Users order candies at random (seeded); each arm offers its own kinds from a tray on its own
side of the cell (outside the common workspace: arm1 at y = -280 mm, arm2 at y = +280 mm) and
puts them into the serving box in the middle (inside the common workspace, |y| <= 150 mm).
Running both arms' apps with the same ``seed`` plays the same stream of orders: each arm serves
the items of an order that its tray holds, one task ``serve-N`` per order, with the gripper
closed to pick and opened over the box.  Because the orders are not known in advance, the arms'
motions are not either: this is the case on-line collision avoidance is for (paper §2).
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
    Step,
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

APP = "candy"
KINDS = {"arm1": ("cola", "lemon", "mint"), "arm2": ("choco", "toffee", "berry")}
"""Candy kinds on each arm's tray."""
TRAY_Y_MM = 280.0
"""|y| of the trays (mm): on each arm's own side, outside the common workspace (|y| > 150)."""
TRAY_X_MM = (290.0, 360.0, 430.0)
"""x of the tray compartments (mm), one per kind."""
PICK_Z_MM = 180.0
"""Height of the tool when gripping a candy in the tray (mm)."""
BOX_CENTRE_MM = (305.0, 0.0)
"""Serving box centre (x, y) in mm: in the middle of the common workspace."""
BOX_DROP_Z_MM = 200.0
"""Height of the tool when releasing a candy over the box (mm)."""
BOX_HALF_MM = (25.0, 40.0)
"""Half-size (x, |y|) of the area each arm drops into (mm); arm1 drops at y < 0, arm2 at y > 0."""
USERS = ("Aiko", "Ben", "Chen", "Dana", "Emi", "Femi")


@dataclass(frozen=True)
class Order:
    """Order ``number`` (from 1) by ``user``: candy kinds, in the order asked."""

    number: int
    user: str
    items: tuple[str, ...]


def orders(seed: int, count: int) -> list[Order]:
    """``count`` random orders (1-3 candies of any kind, either arm's), the same for a seed."""
    rng = random.Random(f"candy-orders:{seed}")
    every = [k for kinds in KINDS.values() for k in kinds]
    return [
        Order(n, rng.choice(USERS), tuple(rng.choice(every) for _ in range(rng.randint(1, 3))))
        for n in range(1, count + 1)
    ]


def tray_pose(arm: str, kind: str) -> PoseMmDeg:
    """Where ``arm`` grips a candy of ``kind`` in its tray (mm, deg)."""
    slot = KINDS[arm].index(kind)
    return down(TRAY_X_MM[slot], TRAY_Y_MM * side_of(arm), PICK_Z_MM)


def drop_pose(arm: str, rng: random.Random) -> PoseMmDeg:
    """A random point over ``arm``'s half of the serving box (mm, deg)."""
    hx, hy = BOX_HALF_MM
    x = BOX_CENTRE_MM[0] + rng.uniform(-hx, hx)
    y = side_of(arm) * rng.uniform(10.0, hy)
    return down(round(x, 1), round(y, 1), BOX_DROP_Z_MM)


def plan(arm: str, *, seed: int, count: int = 3) -> list[TaskPlan]:
    """The tasks of ``arm`` for the first ``count`` orders of ``seed``: one ``serve-N`` task per
    order holding one of its kinds (orders with none of them are skipped), then ``rest``."""
    rng = random.Random(f"candy-drops:{seed}:{arm}")
    plans = [TaskPlan("open", (OPEN,))]
    for order in orders(seed, count):
        mine = [k for k in order.items if k in KINDS[arm]]
        if not mine:
            continue
        steps: list[Step] = []
        for kind in mine:
            steps += pick_and_place(tray_pose(arm, kind), drop_pose(arm, rng), kind)
        plans.append(TaskPlan(f"serve-{order.number}", tuple(steps)))
    plans.append(TaskPlan("rest", (move(rest_pose(arm), "rest"),)))
    return plans


async def run(
    client: Client, *, seed: int = 0, count: int = 3, task_timeout: float | None = None
) -> AppReport:
    """Serve ``count`` orders of ``seed`` with ``client``'s arm (an application session)."""
    arm = client.arm or ""
    report = await run_plan(
        client, plan(arm, seed=seed, count=count), app=APP, task_timeout=task_timeout
    )
    for order in orders(seed, count):
        mine = [k for k in order.items if k in KINDS[arm]]
        if mine:
            report.details.append(f"order {order.number} for {order.user}: {', '.join(mine)}")
    return report


async def main(
    endpoint: Endpoint,
    *,
    seed: int = 0,
    count: int = 3,
    task_timeout: float | None = None,
    say: Callable[[str], None] | None = None,
) -> AppReport:
    """Connect as ``endpoint.arm``'s application and serve ``count`` orders (CLI entry)."""
    return await run_single_session(
        endpoint, APP, run, seed=seed, count=count, task_timeout=task_timeout, say=say
    )
