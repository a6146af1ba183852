"""The daemon's loop health for operators and soak runs: how many asyncio tasks its event loop
holds and how many client sessions are open.  ``cospace serve`` logs it as one line on SIGUSR1
(:data:`HEALTH_LINE`, parsed back by :func:`parse_health`); nothing on the wire changes."""

from __future__ import annotations

import asyncio
import re
from dataclasses import dataclass

HEALTH_LINE = "loop health: tasks={tasks} sessions={sessions}"
"""The log line's text (``str.format`` fields of :class:`LoopHealth`)."""
_HEALTH_RE = re.compile(r"loop health: tasks=(\d+) sessions=(\d+)")


@dataclass(frozen=True)
class LoopHealth:
    """Counts of the running daemon's event loop."""

    tasks: int
    """``len(asyncio.all_tasks())``: every task of the loop, the caller's included."""
    sessions: int
    """Client sessions open (before and after ``hello``)."""

    def line(self) -> str:
        """The log line (:data:`HEALTH_LINE`)."""
        return HEALTH_LINE.format(tasks=self.tasks, sessions=self.sessions)


def loop_health(sessions: int) -> LoopHealth:
    """The health of the running loop (call from within it)."""
    return LoopHealth(tasks=len(asyncio.all_tasks()), sessions=sessions)


def parse_health(text: str) -> list[LoopHealth]:
    """Every health line in ``text`` (a daemon's log), in order."""
    return [LoopHealth(int(t), int(s)) for t, s in _HEALTH_RE.findall(text)]
