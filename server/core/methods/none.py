"""Method ``none``: no collision avoidance; every command is released as soon as it is the head."""

from __future__ import annotations

from typing import TYPE_CHECKING

from cospace.protocol.commands import PtpMove
from cospace.server.core.methods.base import Decision, Method
from cospace.server.core.paths import PathSweep

if TYPE_CHECKING:
    from cospace.server.core.planner import ArmRecord


class NoAvoidance(Method):
    """Release everything in order (the baseline T1 of the paper's Table 4)."""

    name = "none"

    def decide(
        self, rec: ArmRecord, head: PtpMove, sweep: PathSweep | None, now: float
    ) -> Decision:
        """Always go."""
        return Decision(go=(head, None))
