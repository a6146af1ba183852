"""Arm states of the planner (paper §4.2.3 Step 1) and every allowed transition, in one table.

- ``IDLE``: no command to run; the arm stands still.
- ``BUSY``: a command released to the controller is running (motion, gripper or dwell).
- ``WAIT``: the next command waits for common elements; the arm stands still.

Transitions happen only through :func:`transition`, so a wrong one fails loudly instead of
leaving the planner in a state the methods do not expect.
"""

from __future__ import annotations

from typing import Literal

from cospace.server.core.events import ArmStateName

Trigger = Literal["release", "blocked", "done", "failed", "queue_empty"]

TRANSITIONS: dict[tuple[ArmStateName, Trigger], ArmStateName] = {
    ("IDLE", "release"): "BUSY",
    ("WAIT", "release"): "BUSY",
    ("IDLE", "blocked"): "WAIT",
    ("WAIT", "blocked"): "WAIT",
    ("BUSY", "done"): "IDLE",
    ("BUSY", "failed"): "IDLE",
    ("WAIT", "queue_empty"): "IDLE",
    ("IDLE", "queue_empty"): "IDLE",
}


class IllegalTransition(RuntimeError):
    """A transition the table does not allow: a bug in the planner, never bad input."""


def transition(state: ArmStateName, trigger: Trigger) -> ArmStateName:
    """The state after ``trigger`` in ``state``; :class:`IllegalTransition` if not allowed."""
    try:
        return TRANSITIONS[(state, trigger)]
    except KeyError:
        raise IllegalTransition(f"no transition from {state} on {trigger}") from None
