"""What the example applications share: plans as data, the paper cell's layout, and a runner.

An application is planned as a list of :class:`TaskPlan` (paper §3: an *operation* is a series
of *tasks*, a task a series of *motions*).  Each task has a name, its steps (PTP moves in the
paper's notation, gripper, dwell) and the tasks of other arms it must wait for (paper §3.4,
task-finished flags).  :func:`run_plan` executes a plan on a
:class:`~cospace.clients.client.Client`: per task, wait for the prerequisite ``taskDone`` flags on
an observer session, then ``taskBegin``, the steps (sent back to back, the planner queues them),
``taskEnd``, and wait for this task's ``taskDone``.

Layout of the paper's cell (``deploy/cells/paper.toml``, mm in the workspace frame W): arm1's
base at y = -250, arm2's at y = +250, both facing +x; the common workspace is |y| <= 150.
Every pose is "tool down" (roll = pitch = yaw = 0) with x in 250..450 and z in 150..350; own-side
poses have |y| >= 200, shared poses in the middle x in 260..350, |y| <= 50, z <= 260 (where
both arms' IK reaches, checked in ``tests/clients``).
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

from cospace.clients.client import Client, Connecting, connect

PoseMmDeg = tuple[float, float, float, float, float, float]
"""(x, y, z) in mm and (roll, pitch, yaw) in degrees, in W, tool-down convention."""

StepKind = Literal["move", "open", "close", "dwell"]

APPROACH_MM = 80.0
"""Height (mm) above a pick or place point from which the gripper descends vertically."""
REST_Z_MM = 300.0
"""Height (mm) of an arm's resting pose on its own side."""
SIDE_OF = {"arm1": -1, "arm2": 1}
"""Sign of y on each arm's own side of the paper's cell."""


def down(x: float, y: float, z: float) -> PoseMmDeg:
    """Tool-down pose at (x, y, z) mm."""
    return (float(x), float(y), float(z), 0.0, 0.0, 0.0)


def above(p: PoseMmDeg, dz: float = APPROACH_MM) -> PoseMmDeg:
    """``p`` raised by ``dz`` mm."""
    return (p[0], p[1], p[2] + dz, p[3], p[4], p[5])


def side_of(arm: str) -> int:
    """-1 when ``arm``'s own side is y < 0 (arm1), +1 when y > 0 (arm2) in the paper's cell."""
    try:
        return SIDE_OF[arm]
    except KeyError:
        raise ValueError(
            f"the example apps know the paper cell's arm1 and arm2, not {arm!r}"
        ) from None


def rest_pose(arm: str) -> PoseMmDeg:
    """Where ``arm`` waits, on its own side: (300, -/+250, 300) mm."""
    return down(300.0, 250.0 * side_of(arm), REST_Z_MM)


@dataclass(frozen=True)
class Step:
    """One motion command: ``move`` to ``pose`` (mm, deg), ``open`` / ``close`` the gripper, or
    ``dwell`` for ``seconds`` (s)."""

    kind: StepKind
    pose: PoseMmDeg | None = None
    seconds: float = 0.0
    label: str = ""


def move(pose: PoseMmDeg, label: str = "") -> Step:
    """A PTP move to ``pose`` (mm, deg)."""
    return Step("move", pose, label=label)


OPEN = Step("open")
CLOSE = Step("close")


def pick_and_place(pick: PoseMmDeg, place: PoseMmDeg, what: str = "") -> list[Step]:
    """Steps to carry a part from ``pick`` to ``place`` (mm, deg) with vertical approaches:
    above pick, pick, close, above pick, above place, place, open, above place."""
    return [
        move(above(pick), f"above {what} pick".strip()),
        move(pick, f"pick {what}".strip()),
        CLOSE,
        move(above(pick)),
        move(above(place), f"above {what} place".strip()),
        move(place, f"place {what}".strip()),
        OPEN,
        move(above(place)),
    ]


@dataclass(frozen=True)
class TaskPlan:
    """One task: ``name``, its ``steps``, and ``after``: ``(arm, task)`` flags to wait for."""

    name: str
    steps: tuple[Step, ...]
    after: tuple[tuple[str, str], ...] = ()


@dataclass
class AppReport:
    """What a run did: tasks completed in order, commands sent, wall time (s)."""

    app: str
    arm: str
    tasks: list[str] = field(default_factory=list)
    commands: int = 0
    elapsed_s: float = 0.0
    details: list[str] = field(default_factory=list)


def poses_of(plans: Sequence[TaskPlan]) -> list[PoseMmDeg]:
    """Every move target of ``plans``, in order (mm, deg)."""
    return [s.pose for p in plans for s in p.steps if s.kind == "move" and s.pose is not None]


async def send_step(client: Client, step: Step) -> int:
    """Send one step as its MLI command; returns the command id once accepted."""
    if step.kind == "move":
        assert step.pose is not None
        return await client.move_to_pose_mm_deg(*step.pose)
    if step.kind == "open":
        return await client.openGripper()
    if step.kind == "close":
        return await client.closeGripper()
    return await client.dwell(step.seconds)


async def run_plan(
    client: Client,
    plans: Sequence[TaskPlan],
    *,
    app: str,
    observer: Client | None = None,
    task_timeout: float | None = None,
    say: Callable[[str], None] | None = None,
) -> AppReport:
    """Execute ``plans`` on ``client`` (an application session); see the module docstring.

    ``observer`` (an observer session) is needed when a task waits for another arm's flags;
    ``task_timeout`` (s) bounds each task's wait; ``say`` receives progress lines for people.
    Raises :class:`~cospace.clients.client.CommandRefused` /
    :class:`~cospace.clients.client.CommandFailed` when a command does not succeed (the task's
    ``taskEnd`` is then not sent).
    """
    report = AppReport(app=app, arm=client.arm or "?")
    started = time.monotonic()
    for plan in plans:
        for arm, task in plan.after:
            if observer is None:
                raise ValueError(f"task {plan.name!r} waits for {arm}'s {task!r}: needs observer")
            if say:
                say(f"{plan.name}: waiting for {arm}'s task {task!r}")
            await observer.wait_task(task, arm=arm, timeout=task_timeout)
        async with client.task(plan.name, timeout=task_timeout):
            for step in plan.steps:
                await send_step(client, step)
                report.commands += 1
        report.tasks.append(plan.name)
        if say:
            say(f"{plan.name}: done ({len(plan.steps)} commands)")
    report.elapsed_s = time.monotonic() - started
    return report


@dataclass(frozen=True)
class Endpoint:
    """Where and as whom an app connects: the planner's ``host`` / ``port``, the ``arm`` to
    command with its ``credential``, and the ``observer_credential`` for observer sessions."""

    host: str
    port: int
    arm: str
    credential: str | None = None
    observer_credential: str | None = None
    reply_timeout: float | None = 30.0

    def application(self, client: str) -> Connecting:
        """An application session for :attr:`arm` (``async with ep.application(...) as c``)."""
        return connect(
            self.host,
            self.port,
            role="application",
            arm=self.arm,
            credential=self.credential,
            client=client,
            reply_timeout=self.reply_timeout,
        )

    def observer(self, client: str, arm: str | None = None) -> Connecting:
        """An observer session following ``arm`` (None: every arm)."""
        return connect(
            self.host,
            self.port,
            role="observer",
            arm=arm,
            credential=self.observer_credential,
            client=client,
            reply_timeout=self.reply_timeout,
        )


AppRun = Callable[..., Awaitable[AppReport]]
"""An app's ``run(client, *, seed, count, task_timeout)``."""


async def run_single_session(
    endpoint: Endpoint,
    app: str,
    run: AppRun,
    *,
    seed: int,
    count: int,
    task_timeout: float | None,
    say: Callable[[str], None] | None,
) -> AppReport:
    """CLI entry shared by apps that need only their own application session: connect as
    ``endpoint.arm``, ``run`` the app, print its details with ``say``."""
    async with endpoint.application(f"cospace-{app}/0.1") as client:
        report = await run(client, seed=seed, count=count, task_timeout=task_timeout)
    if say:
        for line in report.details:
            say(line)
    return report
