"""The interface every release policy implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import ControllerCommand, PtpMove
from cospace.server.core.paths import PathSweep

if TYPE_CHECKING:
    from cospace.server.core.actions import Action
    from cospace.server.core.planner import ArmRecord, Planner

IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Decision:
    """What to do with an arm's head motion now.

    ``go`` is ``(command, sweep)`` to release (the application's own move, or a planner-made
    one towards a waiting position); otherwise the arm waits for ``reason`` on ``blocked_by``.
    """

    go: tuple[PtpMove, PathSweep | None] | None = None
    reason: str = ""
    blocked_by: tuple[int, ...] = ()
    reserve: IntArray | None = None
    """Elements to reserve for ``go`` instead of its whole sweep (a guarded release only)."""


class Method:
    """Base class of release policies; the planner calls these hooks."""

    name = "base"
    reserves = False
    """Whether the method keeps element reservations (and the safety rules that go with them)."""
    needs_sweep = False
    """Whether the method needs the sampled sweep of a motion before deciding."""

    def attach(self, planner: Planner) -> None:
        """Called once by the planner that uses this method."""
        self.planner = planner

    def decide(
        self, rec: ArmRecord, head: PtpMove, sweep: PathSweep | None, now: float
    ) -> Decision:
        """Decide about ``rec``'s head motion (its sweep from where the arm stands)."""
        raise NotImplementedError

    def on_release(
        self,
        rec: ArmRecord,
        cmd: ControllerCommand,
        sweep: PathSweep | None,
        now: float,
        out: list[Action],
    ) -> None:
        """``cmd`` of ``rec`` was just released along ``sweep``."""

    def on_update(self, now: float, out: list[Action]) -> None:
        """Called before every dispatch (after feedback, completions, ticks, submissions)."""

    def on_tick(self, now: float, out: list[Action]) -> None:
        """Called at every planner tick, after the watchdogs and the dispatch."""

    def holds(self, rec: ArmRecord, now: float) -> bool:
        """True while the method holds ``rec``'s motion (its feedback may stand still)."""
        return False

    def done_outside(self, rec: ArmRecord, now: float) -> str | None:
        """Called when ``rec``'s controller reports its command in flight done, before anything
        is updated: why that completion means the arm left its reservation (the planner raises
        ``left_reservation``), or None."""
        return None

    def on_done(self, rec: ArmRecord, cmd: ControllerCommand, now: float) -> None:
        """A released command of ``rec`` completed."""

    def on_failed(self, rec: ArmRecord, now: float) -> None:
        """A released command of ``rec`` failed at the controller."""

    def resolve(self, now: float, out: list[Action]) -> bool:
        """Called when nothing more can be released: break deadlocks; True if it released."""
        return False

    def keeps_aside(self, arm: int) -> bool:
        """True while displaced ``arm`` stands where the method's step-aside plan left it
        between two moves: its return waits (returning would rebuild the deadlock the plan
        is breaking, and the same first move would be made again)."""
        return False
