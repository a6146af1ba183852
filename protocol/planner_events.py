"""The planner's events: what it tells an arm's application (and observers) about its commands
and its arm — frozen, plain data (SI units), matched by type.

They live in ``protocol`` because they cross the edge: the planner core returns them inside its
actions (:class:`cospace.server.core.actions.Notify`) and :func:`cospace.protocol.convert.
event_to_wire` turns each into its wire event (``accepted``, ``waiting``, ``started``, ...), the
same way :mod:`cospace.protocol.commands` holds the commands going the other way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

IntArray = npt.NDArray[np.int64]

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
    """Command ``cmd_id`` (or a planner move serving it) was released to the controller.

    ``target``: for a planner move (``origin`` ``wp``, ``step_aside`` or ``return``), the
    configuration it ends in (rad): the waiting position, step-aside target or the pose it
    returns to; None for the application's own.
    """

    cmd_id: str
    controller_cmd_id: str
    origin: str = "app"
    target: tuple[float, ...] | None = None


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


FaultCode = Literal[
    "stale_feedback", "left_reservation", "unknown_position", "controller_failed", "clock_mismatch"
]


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


@dataclass(frozen=True)
class Displaced:
    """The planner moves this arm away from the pose its application last put it at (a
    deadlock step-aside or retreat, controller command ``controller_cmd_id``, ``origin``
    ``step_aside``): the pose is no longer the application's.  The planner brings the arm back
    (:class:`Returned`) once the way is free, unless the application's next motion is queued
    first.  ``controller_cmd_id`` is empty when no way back exists and the arm keeps the pose
    it stands at as its own (``reason`` says so)."""

    controller_cmd_id: str
    origin: str
    reason: str


@dataclass(frozen=True)
class Returned:
    """The arm is back at the pose its application last put it at (the planner's return
    move ``controller_cmd_id`` is done)."""

    controller_cmd_id: str


def _no_elements() -> IntArray:
    return np.zeros(0, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class Reservations:
    """What this arm holds changed (to observers only; made by the daemon from the planner's
    reservation table): ``seq`` numbers these events per arm (1, 2, ...; one more than the
    last, so an observer sees a gap); ``add`` / ``remove`` are the elements gained / freed
    since event ``seq - 1`` (sorted flat grid indices), or, when ``full``, ``add`` is everything
    held as of ``seq`` (a snapshot: replace, do not merge); ``count`` is how many elements the
    arm holds once this event is applied.  (Arrays, not tuples: a snapshot may hold tens of
    thousands of elements; compared by identity.)"""

    seq: int
    count: int
    add: IntArray = field(default_factory=_no_elements)
    remove: IntArray = field(default_factory=_no_elements)
    full: bool = False


@dataclass(frozen=True)
class AuthorityGiven:
    """A movement authority was sent to this arm's controller (method ``guarded``; to
    observers only): controller command ``controller_cmd_id`` may not pass fraction ``limit``
    of its path, reached at configuration ``q_limit`` (rad), for ``ttl`` s unless renewed."""

    controller_cmd_id: str
    limit: float
    q_limit: tuple[float, ...]
    ttl: float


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
    | Displaced
    | Returned
    | Reservations
    | AuthorityGiven
)

__all__ = [
    "Accepted",
    "ArmStateName",
    "AuthorityGiven",
    "Displaced",
    "Done",
    "Failed",
    "Fault",
    "FaultCode",
    "Held",
    "PlannerEvent",
    "RejectCode",
    "Rejected",
    "Reservations",
    "Resumed",
    "Returned",
    "Started",
    "StateChanged",
    "TaskDone",
    "Waiting",
]
