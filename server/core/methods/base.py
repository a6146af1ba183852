"""The interface every release policy implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from cospace.protocol.commands import ControllerCommand, PtpMove
from cospace.server.core.paths import PathSweep

if TYPE_CHECKING:
    from cospace.server.core.events import Action
    from cospace.server.core.planner import ArmRecord, Planner


@dataclass(frozen=True)
class Decision:
    """What to do with an arm's head motion now.

    ``go`` is ``(command, sweep)`` to release (the application's own move, or a planner-made
    one towards a waiting position); otherwise the arm waits for ``reason`` on ``blocked_by``.
    """

    go: tuple[PtpMove, PathSweep | None] | None = None
    reason: str = ""
    blocked_by: tuple[int, ...] = ()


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

    def on_done(self, rec: ArmRecord, cmd: ControllerCommand, now: float) -> None:
        """A released command of ``rec`` completed."""

    def on_failed(self, rec: ArmRecord, now: float) -> None:
        """A released command of ``rec`` failed at the controller."""

    def resolve(self, now: float, out: list[Action]) -> bool:
        """Called when nothing more can be released: break deadlocks; True if it released."""
        return False
