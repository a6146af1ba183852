"""Example applications from the paper, on the cospace client library.

- :mod:`cospace.clients.apps.candy`: candy serving (Fig. 1), random users' orders into a shared box;
- :mod:`cospace.clients.apps.bin_picking`: bin picking from a shared bin, random "vision" poses;
- :mod:`cospace.clients.apps.assembly`: ordered tasks, part B after arm1's task-finished flag for A
  (§3.4), learnt through an observer session.

Each module has ``plan(arm, *, seed, ...)`` (the tasks, as data, mm and degrees),
``run(client, *, seed, ...)`` (execute on a connected application session) and
``main(endpoint, *, seed, count, task_timeout, say)`` (connect and run; ``cospace client app``).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Protocol

from cospace.clients.apps import assembly, bin_picking, candy
from cospace.clients.apps.common import AppReport, Endpoint


class AppMain(Protocol):
    """The signature of every app's ``main``; ``count`` is orders, parts or products."""

    def __call__(
        self,
        endpoint: Endpoint,
        *,
        seed: int = ...,
        count: int = ...,
        task_timeout: float | None = ...,
        say: Callable[[str], None] | None = ...,
    ) -> Awaitable[AppReport]: ...


APPS: dict[str, AppMain] = {
    "candy": candy.main,
    "bin": bin_picking.main,
    "assembly": assembly.main,
}
"""App name (as ``cospace client app NAME``) -> its ``main``."""

COUNT_DEFAULTS = {"candy": 3, "bin": 4, "assembly": 1}
"""Default ``count`` per app: orders, parts, products."""

__all__ = ["APPS", "COUNT_DEFAULTS", "AppMain", "AppReport", "Endpoint"]
