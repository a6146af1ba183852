"""What the planner returns: actions for the shell to carry out, and events for applications.

The pure core never sends anything itself: every call of
:class:`cospace.server.core.planner.Planner` returns a list of actions, which the daemon (or the
lockstep harness) carries out in order:

- :class:`Release`: send ``command`` to ``arm``'s controller now.
- :class:`Notify`: tell ``arm``'s application (and observers) about ``event``.
- :class:`Authorize`: give ``arm``'s controller a movement authority (``guarded`` method).
- :class:`Hold` / :class:`Resume`: hold ``arm``'s motion (the planner's own channel, beside
  the controller's authority) / let it go on; :class:`Stop`: end it (a hold that lasted
  longer than ``timing.deadlock_fail_s``).

Events are frozen and carry only plain data (SI units).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from cospace.protocol.commands import ControllerCommand

ArmStateName = Literal["IDLE", "BUSY", "WAIT"]

RejectCode = Literal[
    "unreachable", "out_of_workspace", "queue_full", "bad_command", "failed", "deadlock"
]


@dataclass(frozen=True)
class Accepted:
    """Command ``cmd_id`` was queued."""

    cmd_id: str


@dataclass(frozen=True)
class Rejected:
    """Command ``cmd_id`` was refused at submission; nothing of it will run."""

    cmd_id: str
    code: RejectCode
    reason: str


@dataclass(frozen=True)
class Waiting:
    """Command ``cmd_id`` waits: ``reason`` and the arms holding what it needs."""

    cmd_id: str
    reason: str
    blocked_by: tuple[str, ...] = ()


@dataclass(frozen=True)
class Started:
    """Command ``cmd_id`` (or a planner move serving it) was released to the controller."""

    cmd_id: str
    controller_cmd_id: str
    origin: str = "app"


@dataclass(frozen=True)
class Done:
    """Command ``cmd_id`` finished."""

    cmd_id: str


@dataclass(frozen=True)
class Failed:
    """Command ``cmd_id`` ended without completing; ``reason`` says why."""

    cmd_id: str
    code: RejectCode
    reason: str


@dataclass(frozen=True)
class TaskDone:
    """Every command of task ``task`` on this arm is done (paper §3.4 task-finished flag)."""

    task: str


@dataclass(frozen=True)
class StateChanged:
    """The arm's planner state changed (IDLE / BUSY / WAIT)."""

    state: ArmStateName


FaultCode = Literal["stale_feedback", "left_reservation", "unknown_position", "controller_failed"]


@dataclass(frozen=True)
class Fault:
    """Something is wrong with this arm; releases are held while ``active``."""

    code: FaultCode
    reason: str
    active: bool = True


@dataclass(frozen=True)
class Held:
    """The planner holds this arm's motion for command ``cmd_id``: ``reason``."""

    cmd_id: str
    reason: str


@dataclass(frozen=True)
class Resumed:
    """The planner let this arm's motion for command ``cmd_id`` go on."""

    cmd_id: str


PlannerEvent = (
    Accepted
    | Rejected
    | Waiting
    | Started
    | Done
    | Failed
    | TaskDone
    | StateChanged
    | Fault
    | Held
    | Resumed
)


@dataclass(frozen=True)
class Release:
    """Send ``command`` to ``arm``'s controller; it serves the application command ``for_cmd``."""

    arm: str
    command: ControllerCommand
    for_cmd: str


@dataclass(frozen=True)
class Notify:
    """Tell ``arm``'s application about ``event``."""

    arm: str
    event: PlannerEvent


@dataclass(frozen=True)
class Authorize:
    """A movement authority for ``arm``'s controller command ``cmd_id``: the arm may not pass
    ``limit`` along that command's path (fraction 0..1, measured as the arm's path model
    measures it: tool distance for ``linear``, joint-space distance for ``joint``), whose
    configuration is ``q_limit`` (rad); unrenewed, it expires at ``expires`` (s, planner
    time) and the controller then holds the arm until resumed.  ``limit = 1`` is the whole
    motion."""

    arm: str
    cmd_id: str
    limit: float
    q_limit: tuple[float, ...]
    expires: float


@dataclass(frozen=True)
class Hold:
    """Hold ``arm``'s motion now (decelerate on its path and wait): ``why``."""

    arm: str
    why: str


@dataclass(frozen=True)
class Resume:
    """Let ``arm``'s held motion go on."""

    arm: str


@dataclass(frozen=True)
class Stop:
    """Stop ``arm``'s motion for good (MCI ``stop``: brake to rest, drop what is queued at the
    controller); the controller then reports the motion failed: ``why``."""

    arm: str
    why: str


Action = Release | Notify | Authorize | Hold | Resume | Stop
