"""Admission before authentication is cheap and bounded (issue 13, item 2;
``server/daemon/admission.py``): idle or flooding strangers cannot lock out an application, and
every refusal is told with a reason before the connection closes."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

import pytest

from cospace.robots.cell import CellConfig

from .conftest import TIMEOUT_S, RawPeer, Rig

pytestmark = pytest.mark.asyncio

STRANGERS = 32
"""``network.max_unauthenticated`` of the paper cell (the default; checked below)."""


async def test_the_paper_cell_has_the_default_budgets(paper_cell: CellConfig) -> None:
    net = paper_cell.network
    assert (net.max_unauthenticated, net.max_connections) == (STRANGERS, 64)
    assert net.hello_timeout_s == 5.0 and net.max_pre_hello_requests == 2048


def with_network(config: CellConfig, **fields: Any) -> CellConfig:
    net = config.network.model_copy(update=fields)
    return config.model_copy(update={"network": net})


def closing(msgs: list[dict[str, Any]]) -> dict[str, Any]:
    """The ``closing`` event among ``msgs`` (the test fails without one)."""
    found = [msg for msg in msgs if msg.get("event") == "closing"]
    assert found, f"closed without a closing event: {msgs}"
    assert found[0]["reason"], found[0]
    return found[0]


async def test_idle_strangers_do_not_lock_out_a_hello(rig: Rig) -> None:
    """More idle pre-hello sockets than every budget: a newcomer is served at once, and each
    stranger closed to make room is told why."""
    n = 100  # more than max_connections (64) and max_unauthenticated (32) together
    budget = STRANGERS
    idle = [await RawPeer.connect(rig.port) for _ in range(n)]
    rig.peers += idle
    await asyncio.sleep(0.2)
    t0 = time.monotonic()
    app = await rig.app("arm1")
    assert time.monotonic() - t0 < 1.0
    await app.wait_done(await app.dwell(0.05), timeout=TIMEOUT_S)
    obs = await rig.observer()
    assert (await obs.getStatus()).state == "running"
    # the oldest were closed, each with a reason; the newest still wait for their hello
    evicted = 0
    for peer in idle[: n - budget]:
        event = closing(await peer.eof(timeout=2.0))
        assert (event["rc"], event["code"]) == (-107, "rate_limited")
        assert "max_unauthenticated" in event["reason"]
        evicted += 1
    assert evicted == n - budget
    assert len(rig.d.admission.strangers) <= budget


async def test_hello_deadline_closes_a_silent_connection_with_a_reason(
    rig_factory: Callable[..., Rig], paper_cell: CellConfig
) -> None:
    rig = await rig_factory(config=with_network(paper_cell, hello_timeout_s=0.3)).start()
    peer = await rig.raw()
    t0 = time.monotonic()
    event = closing(await peer.eof(timeout=3.0))
    assert 0.25 < time.monotonic() - t0 < 2.0
    assert (event["rc"], event["code"]) == (-100, "unauthorized")
    assert "hello_timeout_s" in event["reason"]
    # a client that says hello in time is not affected by the deadline
    app = await rig.app("arm1")
    await asyncio.sleep(0.5)
    await app.wait_done(await app.dwell(0.05), timeout=TIMEOUT_S)
    assert rig.d.admission.refused["hello_timeout"] == 1


async def test_requests_before_hello_are_refused_cheaply_and_bounded(
    rig_factory: Callable[..., Rig], paper_cell: CellConfig
) -> None:
    """Each line before hello gets ``unauthorized`` with its id; past the budget the connection
    is told why and closed.  A hello within the budget still works."""
    config = with_network(paper_cell, max_pre_hello_requests=10)
    rig = await rig_factory(config=config).start()
    peer = await rig.raw()
    for i in range(10):
        peer.send_raw(b'{"v":1,"id":%d,"op":"getStatus"}\n' % i)
    peer.send_raw(b'{"v":1,"id":"x","op":"getStatus","extra":[1,2]}\n')
    rest = await peer.eof(timeout=3.0)
    replies = [msg for msg in rest if "re" in msg]
    assert [r["re"] for r in replies] == list(range(10))
    assert {(r["rc"], r["code"], r["error"]["field"]) for r in replies} == {
        (-100, "unauthorized", "op")
    }
    assert all(r["error"]["reason"] == "say hello first" for r in replies)
    event = closing(rest)
    assert event["code"] == "unauthorized" and "max_pre_hello_requests" in event["reason"]
    # a few stray lines, then hello: served
    other = await rig.raw()
    assert (await other.request("getState"))["code"] == "unauthorized"
    reply = await other.request(
        "hello", role="observer", credential=rig.config.network.observer_credential
    )
    assert reply["code"] == "OK"
    assert (await other.request("getStatus"))["code"] == "OK"


async def test_the_members_budget_refuses_a_hello_with_a_reason(
    rig_factory: Callable[..., Rig], paper_cell: CellConfig
) -> None:
    """Sessions that said hello have their own budget: an observer past it gets a refused
    hello (``rate_limited``, with the reason) and a ``closing`` event, not a silent close; an
    application for a free arm is still served."""
    rig = await rig_factory(config=with_network(paper_cell, max_connections=2)).start()
    await rig.app("arm1")
    await rig.observer()
    peer = await rig.raw()
    rid = peer.send("hello", role="observer", credential=rig.config.network.observer_credential)
    rest = await peer.eof(timeout=3.0)
    reply = next(msg for msg in rest if msg.get("re") == rid)
    assert (reply["rc"], reply["code"]) == (-107, "rate_limited")
    assert "max_connections" in reply["error"]["reason"]
    closing(rest)
    # observers cannot crowd out an application: arm2's is served past the budget
    app2 = await rig.app("arm2")
    await app2.wait_done(await app2.dwell(0.05), timeout=TIMEOUT_S)
    # strangers have a budget of their own: they are still admitted meanwhile
    stranger = await rig.raw()
    assert (await stranger.request("getState"))["code"] == "unauthorized"


async def test_refusals_are_logged_at_a_bounded_rate(
    rig: Rig, caplog: pytest.LogCaptureFixture
) -> None:
    """A burst of refusals of one kind is one log line (and a count), not one line each."""
    caplog.set_level(logging.WARNING, logger="cospace.admission")
    peers = [await RawPeer.connect(rig.port) for _ in range(STRANGERS + 40)]
    rig.peers += peers
    for peer in peers[:40]:
        closing(await peer.eof(timeout=2.0))
    lines = [r for r in caplog.records if "evicted" in r.getMessage()]
    assert rig.d.admission.refused["evicted"] == 40
    assert 1 <= len(lines) <= 2, [r.getMessage() for r in lines]


async def test_a_huge_line_is_answered_not_reset(rig: Rig) -> None:
    """A client still writing a 4 MB line when the daemon refuses it reads the reason: the
    daemon half-closes and drops the rest instead of resetting the connection."""
    peer = await rig.raw()
    peer.send_raw(b'{"v":1,"id":1,"op":"getState","pad":"' + b"x" * 4_000_000 + b'"}\n')
    writing = asyncio.create_task(peer.writer.drain())
    rest = await peer.eof(timeout=5.0)
    with contextlib.suppress(ConnectionError):
        await writing
    assert [msg.get("code") for msg in rest] == ["line_too_long", "line_too_long"]
    assert closing(rest)["rc"] == -106
