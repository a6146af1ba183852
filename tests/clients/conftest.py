"""Fixtures for the client tests: the fake server, the paper cell, both event loops.

Every async test here runs twice, on asyncio's default loop and on uvloop (pytest-asyncio's
``pytest_asyncio_loop_factories`` hook), and fails on exceptions the loop reports unhandled
(e.g. "Task exception was never retrieved").
"""

from __future__ import annotations

import asyncio
import gc
from collections.abc import AsyncIterator, Callable, Mapping
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio

from tests.clients.fake_server import FakeServer

REPO = Path(__file__).resolve().parents[2]
CREDENTIALS = {"arm1": "arm1-demo-secret", "arm2": "arm2-demo-secret"}
OBSERVER_CREDENTIAL = "observer-demo-secret"


def pytest_asyncio_loop_factories(
    config: pytest.Config, item: pytest.Item
) -> Mapping[str, Callable[[], asyncio.AbstractEventLoop]]:
    """Run each async test on asyncio's default loop and on uvloop."""
    factories: dict[str, Callable[[], asyncio.AbstractEventLoop]] = {
        "asyncio": asyncio.new_event_loop
    }
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is a dependency on POSIX
        return factories
    factories["uvloop"] = uvloop.new_event_loop
    return factories


@pytest_asyncio.fixture
async def server() -> AsyncIterator[FakeServer]:
    """A started fake server with the paper cell's credentials; fails the test on any
    exception the event loop reports unhandled."""
    loop = asyncio.get_running_loop()
    errors: list[dict[str, Any]] = []
    old = loop.get_exception_handler()
    loop.set_exception_handler(lambda _loop, ctx: errors.append(ctx))
    srv = FakeServer(credentials=dict(CREDENTIALS), observer_credential=OBSERVER_CREDENTIAL)
    await srv.start()
    try:
        yield srv
    finally:
        await srv.close()
        await asyncio.sleep(0)
        gc.collect()
        loop.set_exception_handler(old)
    assert not errors, f"unhandled loop exceptions: {errors}"
