"""Release policies (methods) of the planner, chosen by name in cell files, the CLI and JSON.

- ``none``: no avoidance; every command is released at once (the paper's T1 runs).
- ``interlock``: method 1, common workspace interlock (paper §4.1).
- ``allocation``: method 2, partitioned workspace allocation with waiting positions and
  deadlock step-aside (paper §4.2, §5).
- ``lookahead``: method 2 with waiting positions kept off earlier arms' next motions.
- ``timed``: method 2 with waiting positions chosen and timed by expected arrival
  (:mod:`cospace.server.core.methods.timed`).
- ``guarded``: ``timed``, plus entry into space other arms are still leaving under a movement
  authority and a stop guard (:mod:`cospace.server.core.methods.guarded`); needs every arm's
  declared stop data.
"""

from __future__ import annotations

from cospace.server.core.methods.allocation import Allocation
from cospace.server.core.methods.base import Decision, Method
from cospace.server.core.methods.guarded import Guarded
from cospace.server.core.methods.interlock import Interlock
from cospace.server.core.methods.lookahead import Lookahead
from cospace.server.core.methods.none import NoAvoidance
from cospace.server.core.methods.timed import Timed

METHOD_NAMES = ("none", "interlock", "allocation", "lookahead", "timed", "guarded")


def make_method(name: str) -> Method:
    """The method called ``name`` (one of :data:`METHOD_NAMES`) with its default settings."""
    if name == "none":
        return NoAvoidance()
    if name == "interlock":
        return Interlock()
    if name == "allocation":
        return Allocation()
    if name == "lookahead":
        return Lookahead()
    if name == "timed":
        return Timed()
    if name == "guarded":
        return Guarded()
    raise ValueError(f"unknown method {name!r}; known: {', '.join(METHOD_NAMES)}")


__all__ = [
    "METHOD_NAMES",
    "Allocation",
    "Decision",
    "Guarded",
    "Interlock",
    "Lookahead",
    "Method",
    "NoAvoidance",
    "Timed",
    "make_method",
]
