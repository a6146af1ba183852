"""Controller links that no client can break (issue 13, item 1).

Once, three clients flooding ``getStatus`` and then resetting their connections cost the daemon
both controller links for good: under uvloop, writing an event to a session whose transport the
reset had already closed raised ``RuntimeError`` inside the controller link's task (which was
publishing a ``position`` event), the task died, and nothing restarted it.  These tests flood
and reset clients while an application moves, publish to a dead session directly, and crash a
link's task on purpose: the links stay up (or come back), the application's moves end ``done``,
and no task exception goes unretrieved (the ``loop_errors`` fixture).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import struct
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from cospace.protocol.planner_events import Fault

from .conftest import TIMEOUT_S, Rig, is_event, table3_X

pytestmark = pytest.mark.asyncio

FLOOD_S = 0.75
"""Wall seconds each flooder floods before it resets its connection."""
ROUNDS = 2


def reset(writer: asyncio.StreamWriter) -> None:
    """Close with a TCP reset (SO_LINGER 0), as a killed client does."""
    sock = writer.get_extra_info("socket")
    with contextlib.suppress(OSError, AttributeError):  # None once the transport closed
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    writer.transport.abort()


async def flooder(port: int, hello: dict[str, Any] | None, seconds: float) -> int:
    """Flood ``getStatus`` lines (after ``hello`` if given) without reading; reset at the end.
    Reconnects when the daemon closes it; returns the lines sent."""
    batch = b"".join(b'{"v":1,"id":%d,"op":"getStatus"}\n' % i for i in range(200))
    sent = 0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        _r, w = await asyncio.open_connection("127.0.0.1", port)
        try:
            if hello is not None:
                w.write(json.dumps({"v": 1, "id": "h", "op": "hello", **hello}).encode() + b"\n")
            while time.monotonic() < t_end:
                w.write(batch)
                sent += 200
                await asyncio.wait_for(w.drain(), 0.5)
        except (ConnectionError, OSError, TimeoutError):
            pass
        finally:
            reset(w)
    return sent


async def watch_links(rig: Rig, stop: asyncio.Event) -> list[str]:
    """Every 5 ms until ``stop``: the links that were seen down."""
    down: list[str] = []
    while not stop.is_set():
        down += [arm for arm, link in rig.d.links.items() if not link.connected]
        await asyncio.sleep(0.005)
    return down


@pytest.mark.parametrize("who", ["no hello", "observer"])
async def test_flood_and_reset_keeps_both_controller_links(rig: Rig, who: str) -> None:
    rec = await rig.recorder()
    app = await rig.app("arm1")
    hello = None
    if who == "observer":
        hello = {"role": "observer", "credential": rig.config.network.observer_credential}
    stop = asyncio.Event()
    watcher = asyncio.create_task(watch_links(rig, stop))
    moves = []
    for i in range(ROUNDS):
        cid = await app.movePTPCartesianAbs(table3_X("arm1", ("C12", "C11")[i % 2]))
        moves.append(cid)
        sent = await asyncio.gather(*(flooder(rig.port, hello, FLOOD_S) for _ in range(3)))
        assert min(sent) > 0
        await asyncio.sleep(0.05)  # feedback keeps flowing past the resets
    for cid in moves:
        await app.wait_done(cid, timeout=TIMEOUT_S)
    stop.set()
    down = await watcher
    assert not down, f"controller links seen down: {sorted(set(down))}"
    assert not rec.of("fault", code="controller_failed"), rec.of("fault")
    assert all(link.restarts == 0 and link.crashes == 0 for link in rig.d.links.values())


async def test_a_dead_session_in_the_publish_path_costs_no_link(rig: Rig) -> None:
    """The root cause, directly: an observer whose transport is already closed while the
    daemon still lists it as open (the window between a reset and its session's task running).
    Feedback keeps coming: the ``position`` events for it are written from inside the
    controller links' read tasks, which a write error (uvloop: ``RuntimeError``) once killed."""
    rec = await rig.recorder()
    before = set(rig.d.connections)
    obs = await rig.raw()
    reply = await obs.request(
        "hello", role="observer", credential=rig.config.network.observer_credential
    )
    assert reply["code"] == "OK"
    (number,) = set(rig.d.connections) - before
    conn = rig.d.connections[number]
    state = rig.d.core.sessions[number]
    conn.writer.transport.abort()
    await asyncio.sleep(0.1)  # the transport is closed (uvloop: its handle too) ...
    # ... and the session not yet known to be (the window, held open)
    conn._closed = False
    state.closed = False
    rig.d.connections[number] = conn
    rig.d.core.sessions[number] = state
    try:
        rig.d.publish("arm1", Fault("controller_failed", "test", active=False))
        q = np.zeros(6)
        for seq in range(10):
            rig.d.position("arm1", q, seq)  # a position event every 5th report
        conn._closed = False
        await asyncio.sleep(0.5)  # real feedback, through both links' tasks
    finally:
        rig.d.connections.pop(number, None)
        rig.d.core.sessions.pop(number, None)
    assert all(link.connected for link in rig.d.links.values())
    assert not rec.of("fault", code="controller_failed", active=True), rec.of("fault")
    app = await rig.app("arm1")
    await app.wait_done(await app.dwell(0.1), timeout=TIMEOUT_S)


@pytest.mark.parametrize("where", ["in a connection", "in the task itself"])
async def test_a_crashing_link_task_is_logged_and_restarted(
    rig: Rig, where: str, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """An unexpected exception in arm1's link (a bug): the arm is held as lost (nothing freed),
    the exception logged, the link back, and arm1 moves again."""
    rec = await rig.recorder("arm1")
    link = rig.d.links["arm1"]
    boom: list[int] = [1]
    if where == "in a connection":
        original_feedback = rig.d.core.feedback

        def feedback(arm: str, q: Any, *args: Any, **kwargs: Any) -> Any:
            if arm == "arm1" and boom:
                boom.pop()
                raise RuntimeError("injected bug in the feedback path")
            return original_feedback(arm, q, *args, **kwargs)

        monkeypatch.setattr(rig.d.core, "feedback", feedback)
    else:  # the connection ends, and reporting the loss fails: the task itself dies
        original_lost = link._on_lost

        def on_lost() -> None:
            original_lost()
            if boom:
                boom.pop()
                raise RuntimeError("injected bug while reporting the loss")

        monkeypatch.setattr(link, "_on_lost", on_lost)
        assert rig.sim is not None
        owner = rig.sim.endpoints["arm1"].owner
        assert owner is not None
        owner.writer.close()  # the controller drops the link
    lost = await rec.wait_for(is_event("fault", "arm1", code="controller_failed", active=True))
    assert "releases held" in lost.reason
    await rec.wait_for(is_event("fault", "arm1", code="controller_failed", active=False))
    await rig.wait_ready()
    if where == "in a connection":
        assert link.crashes == 1 and link.restarts == 0
    else:
        assert link.restarts == 1
    assert "injected bug" in caplog.text
    app = await rig.app("arm1")
    await app.wait_done(await app.movePTPCartesianAbs(table3_X("arm1", "C12")), timeout=TIMEOUT_S)


async def test_a_link_task_that_keeps_crashing_backs_off(
    rig_factory: Callable[..., Rig], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bug that hits every connection does not spin: redials are spaced by the backoff."""
    rig = await rig_factory().start()
    link = rig.d.links["arm2"]
    original = rig.d.core.feedback

    def feedback(arm: str, q: Any, *args: Any, **kwargs: Any) -> Any:
        if arm == "arm2":
            raise RuntimeError("injected bug on every report")
        return original(arm, q, *args, **kwargs)

    monkeypatch.setattr(rig.d.core, "feedback", feedback)
    await asyncio.sleep(0.5)
    # 0.1 + 0.2 + 0.4 s of backoff fit in 0.5 s at most 3-4 times, not hundreds
    assert 1 <= link.crashes <= 4, link.crashes
    monkeypatch.setattr(rig.d.core, "feedback", original)
    await rig.wait_ready(timeout=TIMEOUT_S)
