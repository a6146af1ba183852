"""Assembly with ordered tasks (paper §3.4): part B goes on part A, so B waits for A's flag.

A fixture stands in the middle of the cell (inside the common workspace).  For each product:

- task ``A`` (arm1): take part A from its feeder on arm1's side and install it on the fixture;
- task ``B`` (arm2): take part B from its feeder on arm2's side and install it on top of A —
  **only after** arm1's ``taskDone`` flag for ``A``.

The collision-avoidance planner only orders motions in space; the order of tasks is the
applications' business (paper §3.4): "after receiving flag (A) representing task A finished,
the command of task B would be sent".  An application learns of the other arm's task by
opening an **observer** session and waiting for that arm's ``taskDone``.  With more than one
product, arm1 likewise waits for the previous product's ``B`` (the fixture is then swapped)
before installing the next ``A``.  Task names are ``A`` / ``B`` for the first product and
``A-2`` / ``B-2`` ... after it.  Feeder positions vary a little per part (seeded).

Start both arms' apps before either finishes a task: an observer only learns of ``taskDone``
flags raised while it is connected (the protocol has no query for past flags).
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Callable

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
)
from cospace.clients.client import Client

APP = "assembly"
FIRST_ARM = "arm1"
"""The arm installing part A."""
SECOND_ARM = "arm2"
"""The arm installing part B on A."""
FIXTURE_MM = (320.0, 0.0)
"""Fixture (x, y) in mm, in the middle of the common workspace."""
FIXTURE_Z_MM = {"A": 190.0, "B": 220.0}
"""Tool height (mm) when releasing each part on the fixture (B sits on A, 30 mm higher)."""
FEEDER_MM = (360.0, 280.0, 180.0)
"""Feeder (x, |y|, z) in mm on each arm's own side; |y| > 150, outside the common workspace."""
FEEDER_JITTER_MM = 15.0
"""Largest offset (mm, in x and y) of a part from the feeder's nominal position."""


def task_name(part: str, product: int) -> str:
    """``A`` / ``B`` for product 1, ``A-2`` / ``B-2`` for product 2, ..."""
    return part if product == 1 else f"{part}-{product}"


def part_of(arm: str) -> str:
    """``A`` for :data:`FIRST_ARM`, ``B`` for :data:`SECOND_ARM`."""
    if arm == FIRST_ARM:
        return "A"
    if arm == SECOND_ARM:
        return "B"
    raise ValueError(f"assembly uses {FIRST_ARM} and {SECOND_ARM}, not {arm!r}")


def feeder_pose(arm: str, rng: random.Random) -> PoseMmDeg:
    """Where ``arm`` grips its next part (mm, deg), on its own side."""
    x, y_abs, z = FEEDER_MM
    side = -1.0 if arm == FIRST_ARM else 1.0
    j = FEEDER_JITTER_MM
    return down(round(x + rng.uniform(-j, j), 1), round(side * (y_abs + rng.uniform(-j, j)), 1), z)


def plan(arm: str, *, seed: int, products: int = 1) -> list[TaskPlan]:
    """The tasks of ``arm`` for ``products`` products, with the flags each waits for."""
    part = part_of(arm)
    rng = random.Random(f"assembly-feeder:{seed}:{arm}")
    fixture = down(FIXTURE_MM[0], FIXTURE_MM[1], FIXTURE_Z_MM[part])
    plans = [TaskPlan("open", (OPEN,))]
    for k in range(1, products + 1):
        if part == "A":
            after = () if k == 1 else ((SECOND_ARM, task_name("B", k - 1)),)
        else:
            after = ((FIRST_ARM, task_name("A", k)),)
        steps = (*pick_and_place(feeder_pose(arm, rng), fixture, f"part {part}"),)
        steps += (move(rest_pose(arm), "clear the fixture"),)
        plans.append(TaskPlan(task_name(part, k), steps, after))
    return plans


async def run(
    client: Client,
    *,
    seed: int = 0,
    observer: Client | None = None,
    products: int = 1,
    task_timeout: float | None = None,
) -> AppReport:
    """Install ``client``'s arm's part for ``products`` products.

    ``observer`` is an observer session (of the other arm, or of all arms) connected *before*
    the other arm can finish its task; needed by the second arm always and by the first arm
    when ``products > 1``.
    """
    arm = client.arm or ""
    plans = plan(arm, seed=seed, products=products)
    report = await run_plan(client, plans, app=APP, observer=observer, task_timeout=task_timeout)
    for p in plans:
        for other_arm, task in p.after:
            report.details.append(f"{p.name} after {other_arm}'s {task}")
    return report


async def main(
    endpoint: Endpoint,
    *,
    seed: int = 0,
    count: int = 1,
    task_timeout: float | None = None,
    say: Callable[[str], None] | None = None,
) -> AppReport:
    """Connect ``endpoint.arm``'s application (and, when its tasks wait for the other arm's
    flags, an observer of that arm first) and assemble ``count`` products (CLI entry)."""
    arm = endpoint.arm
    plans = plan(arm, seed=seed, products=count)
    other = {a for p in plans for a, _ in p.after}
    async with contextlib.AsyncExitStack() as stack:
        observer = None
        if other:
            follow = other.pop() if len(other) == 1 else None
            observer = await stack.enter_async_context(
                endpoint.observer(f"cospace-{APP}/0.1 ({arm})", arm=follow)
            )
        client = await stack.enter_async_context(endpoint.application(f"cospace-{APP}/0.1"))
        report = await run_plan(
            client, plans, app=APP, observer=observer, task_timeout=task_timeout, say=say
        )
    return report
