"""Commands never silently dropped: an application that leaves with commands queued, ``stop``,
a controller link cut mid-motion and restored, the whole simulator restarted, the stale-feedback
watchdog, a controller that refuses, and graceful shutdown."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from cospace.clients.client import Client, CommandFailed, CommandRefused, ConnectionLost
from cospace.sim_backend.mli_server import SimServer

from .conftest import (
    ARMS,
    TIMEOUT_S,
    FakeController,
    Recorder,
    Rig,
    is_event,
    table3_X,
)

pytestmark = pytest.mark.asyncio


async def queue_moves(client: Client, arm: str, labels: list[str]) -> list[int]:
    return [await client.movePTPCartesianAbs(table3_X(arm, lab)) for lab in labels]


def ended(rec: Recorder, arm: str, cmd: Any) -> list[Any]:
    """The ``done`` / ``failed`` events of command ``cmd`` of ``arm``."""
    return rec.of("done", arm, cmd=cmd) + rec.of("failed", arm, cmd=cmd)


def record_releases(rig: Rig) -> list[dict[str, Any]]:
    """Wrap every link's ``send_command``: what the world looked like at each release."""
    log: list[dict[str, Any]] = []
    for arm, link in rig.d.links.items():
        original = link.send_command

        def wrapped(cmd: Any, arm: str = arm, original: Callable[..., None] = original) -> None:
            log.append(
                {
                    "arm": arm,
                    "cmd": cmd.id,
                    "wall": time.monotonic(),
                    "links_up": all(lk.connected for lk in rig.d.links.values()),
                    "positions_known": all(r.q is not None for r in rig.d.planner.arms),
                    "sim_busy": {a: ep.controller.busy for a, ep in rig.sim.endpoints.items()}
                    if rig.sim is not None
                    else {},
                }
            )
            original(cmd)

        link.send_command = wrapped  # type: ignore[method-assign]
    return log


# ------------------------------------------------------------------ application side
async def test_application_disconnect_mid_queue(rig: Rig) -> None:
    rec = await rig.recorder()
    app = await rig.app("arm1")
    ids = await queue_moves(app, "arm1", ["C12", "C13", "C14", "C11"])
    await rec.wait_for(is_event("started", "arm1", cmd=ids[0]))
    await app.close()
    # the command in flight completes; the unreleased ones fail with a reason
    await rec.wait_for(is_event("done", "arm1", cmd=ids[0]))
    for cid in ids[1:]:
        failed = await rec.wait_for(is_event("failed", "arm1", cmd=cid))
        assert failed.code == "NG" and "application disconnected" in failed.reason
    for cid in ids:
        assert len(ended(rec, "arm1", cid)) == 1
    assert await rec.settled() == {}
    assert not [e for e in rec.of("started", "arm1") if e.cmd in ids[1:]]
    # ownership is free again; the arm is usable
    again = await rig.app("arm1")
    await again.wait_done(await again.movePTPCartesianAbs(table3_X("arm1", "C11")), timeout=20.0)
    assert rig.sim is not None
    summary = await rig.sim.stop()
    assert summary["arms"]["arm1"]["commands_done"] == 2
    assert summary["collisions"] == 0


async def test_stop_fails_queued_and_current(rig: Rig) -> None:
    rec = await rig.recorder("arm1")
    app = await rig.app("arm1")
    ids = await queue_moves(app, "arm1", ["C12", "C13", "C14"])
    await rec.wait_for(is_event("started", "arm1", cmd=ids[0]))
    await app.stop()
    for cid in ids:
        with pytest.raises(CommandFailed) as err:
            await app.wait_done(cid, timeout=TIMEOUT_S)
        assert err.value.event.reason
    assert (
        "stopped by the application"
        in (await rec.wait_for(is_event("failed", "arm1", cmd=ids[1]))).reason
    )
    # the arm is seen standing again and takes new commands
    await rig.wait_ready()
    await app.wait_done(await app.movePTPCartesianAbs(table3_X("arm1", "C11")), timeout=20.0)


# ------------------------------------------------------------------- controller side
async def test_a_motion_left_paused_at_the_controller_is_stopped_when_the_link_is_back(
    rig_factory: Callable[..., Rig],
) -> None:
    """A motion held at the controller (a guard's hold, an expired authority) when the link
    drops is stopped before the arm is read back: else it would sit first in the controller's
    queue, the next release behind it, and a later ``resume`` would run it unreserved."""
    rig = await rig_factory(speed=10.0).start()
    assert rig.sim is not None
    rec = await rig.recorder()
    app1 = await rig.app("arm1")
    first = (await queue_moves(app1, "arm1", ["C12"]))[0]
    await rec.wait_for(is_event("started", "arm1", cmd=first))
    endpoint = rig.sim.endpoints["arm1"]
    ctrl = endpoint.controller
    async with asyncio.timeout(TIMEOUT_S):
        while not ctrl.busy:
            await asyncio.sleep(0.005)
    ctrl.pause()  # held at the controller, as by the guard: it brakes and rests there
    async with asyncio.timeout(TIMEOUT_S):
        while ctrl.braking or not ctrl.paused:
            await asyncio.sleep(0.005)
    assert ctrl.busy  # the motion waits, paused
    assert endpoint.owner is not None
    endpoint.owner.writer.close()
    failed = await rec.wait_for(is_event("failed", "arm1", cmd=first))
    assert "controller link lost" in failed.reason
    await rec.wait_for(is_event("fault", "arm1", code="controller_failed", active=False))
    async with asyncio.timeout(TIMEOUT_S):
        while ctrl.busy or ctrl.paused:  # stopped: nothing left to resume
            await asyncio.sleep(0.005)
    await rig.wait_ready()
    await app1.wait_done(await app1.movePTPCartesianAbs(table3_X("arm1", "C11")), timeout=20.0)


async def test_controller_link_cut_mid_motion(rig_factory: Callable[..., Rig]) -> None:
    rig = await rig_factory(speed=10.0).start()
    assert rig.sim is not None
    releases = record_releases(rig)
    rec = await rig.recorder()
    app1, app2 = await rig.app("arm1"), await rig.app("arm2")
    first = (await queue_moves(app1, "arm1", ["C12"]))[0]
    await rec.wait_for(is_event("started", "arm1", cmd=first))
    # cut the daemon's connection at the controller mid-motion: the arm keeps moving there
    endpoint = rig.sim.endpoints["arm1"]
    async with asyncio.timeout(TIMEOUT_S):
        while not endpoint.controller.busy:
            await asyncio.sleep(0.005)
    assert endpoint.owner is not None
    endpoint.owner.writer.close()
    t_cut = time.monotonic()
    failed = await rec.wait_for(is_event("failed", "arm1", cmd=first))
    assert "controller link lost" in failed.reason
    fault = await rec.wait_for(is_event("fault", "arm1", code="controller_failed", active=True))
    assert fault.reason
    # arm2's commands are accepted but nothing is released for any arm meanwhile
    later = await queue_moves(app2, "arm2", ["C22", "C21"])
    # arm1's controller may already be linked again (the link redials at once): a command for
    # it is then accepted and held like the others, else refused as not connected
    try:
        arm1_next: list[int] = [await app1.dwell(0.1)]
    except CommandRefused as err:
        assert err.code == "not_connected"
        arm1_next = []
    # the link comes back; releases resume only once arm1 is seen standing
    await rec.wait_for(is_event("fault", "arm1", code="controller_failed", active=False))
    for cid in later:
        await app2.wait_done(cid, timeout=30.0)
    for cid in arm1_next:
        await app1.wait_done(cid, timeout=30.0)
    after_cut = [r for r in releases if r["wall"] > t_cut]
    assert after_cut, "arm2 was never released"
    for r in after_cut:
        assert r["links_up"] and r["positions_known"], r
        if r["arm"] == "arm1":
            break  # arm1 released again (e.g. a step-aside): planned and reserved from here on
        assert not r["sim_busy"]["arm1"], f"released while arm1 still moved unobserved: {r}"
    # arm1 itself works again, from where it really stands
    await app1.wait_done(await app1.movePTPCartesianAbs(table3_X("arm1", "C11")), timeout=30.0)
    assert await rec.settled() == {}
    summary = await rig.sim.stop()
    assert summary["collisions"] == 0


async def test_simulator_restart(rig_factory: Callable[..., Rig], paper_cell: Any) -> None:
    rig = await rig_factory(speed=10.0).start()
    assert rig.sim is not None
    releases = record_releases(rig)
    rec = await rig.recorder()
    app1, app2 = await rig.app("arm1"), await rig.app("arm2")
    a1 = await queue_moves(app1, "arm1", ["C12", "C11"])
    a2 = [await app2.dwell(0.5), *await queue_moves(app2, "arm2", ["C24"])]
    await rec.wait_for(is_event("started", "arm1", cmd=a1[0]))
    old = rig.sim
    ports = old.ports
    await old.stop()
    t_down = time.monotonic()
    # every in-flight command fails with a reason; the queued ones stay queued
    for arm, cid in (("arm1", a1[0]),):
        failed = await rec.wait_for(is_event("failed", arm, cmd=cid))
        assert "controller link lost" in failed.reason
    for arm in ARMS:
        await rec.wait_for(is_event("fault", arm, code="controller_failed", active=True))
    with pytest.raises(CommandRefused) as err:
        await app1.dwell(0.1)
    assert err.value.code == "not_connected"
    await asyncio.sleep(0.3)
    assert not [r for r in releases if r["wall"] > t_down]
    # the controllers come back where the arms stopped
    q_now = {arm: old.sim.q(arm).copy() for arm in ARMS}
    rig.sim = SimServer(paper_cell, speed=rig.speed, ports=ports, q_start=q_now)
    await rig.sim.start()
    for arm in ARMS:
        await rec.wait_for(
            is_event("fault", arm, code="controller_failed", active=False), timeout=15.0
        )
    # the new controllers number their reports from 0 again: positions are known at once
    await rig.wait_ready(timeout=3.0)
    # nothing accepted is lost: each command ends done or failed, the queued ones run
    assert await rec.settled(timeout=30.0) == {}
    assert [e.cmd for e in rec.of("done", "arm1")] == [a1[1]]
    assert set(a2[1:]) <= {e.cmd for e in rec.of("done", "arm2")}
    for r in releases:
        assert r["links_up"] and r["positions_known"], r
    assert (await rig.sim.stop())["collisions"] == 0


# ---------------------------------------------------------- fake controllers: faults
async def test_stale_feedback_watchdog(
    fakes: dict[str, FakeController], rig_factory: Callable[..., Rig]
) -> None:
    rig = rig_factory(speed=1.0)
    await rig.start({arm: ("127.0.0.1", f.port) for arm, f in fakes.items()})
    rec = await rig.recorder()
    app1, app2 = await rig.app("arm1"), await rig.app("arm2")
    await app1.wait_done(await app1.dwell(0.1), timeout=TIMEOUT_S)
    n_before = len(fakes["arm1"].received)
    # arm1's controller stops reporting: the watchdog raises stale_feedback, releases held
    fakes["arm1"].feeding = False
    t_quiet = time.monotonic()
    fault = await rec.wait_for(is_event("fault", "arm1", code="stale_feedback", active=True))
    waited = time.monotonic() - t_quiet
    # from the last report (at most one feedback period before t_quiet), not sooner
    period = fakes["arm1"].feedback_period_s
    assert rig.d.planner.stale_after - 2 * period <= waited < rig.d.planner.stale_after + 1.0
    assert "releases held" in fault.reason
    held = await app1.dwell(0.1)
    # the other arm is still served
    await app2.wait_done(await app2.dwell(0.1), timeout=TIMEOUT_S)
    await asyncio.sleep(0.3)
    assert len(fakes["arm1"].received) == n_before, "released despite stale feedback"
    assert not ended(rec, "arm1", held) and not [
        e for e in rec.of("started", "arm1") if e.cmd == held
    ]
    # feedback resumes: the fault clears and the held command runs
    fakes["arm1"].feeding = True
    await rec.wait_for(is_event("fault", "arm1", code="stale_feedback", active=False))
    await app1.wait_done(held, timeout=TIMEOUT_S)
    assert len(fakes["arm1"].received) == n_before + 1


async def test_reconnect_waits_for_a_standing_arm(
    fakes: dict[str, FakeController], rig_factory: Callable[..., Rig]
) -> None:
    rig = rig_factory(speed=1.0)
    await rig.start({arm: ("127.0.0.1", f.port) for arm, f in fakes.items()})
    rec = await rig.recorder()
    app1, app2 = await rig.app("arm1"), await rig.app("arm2")
    fakes["arm1"].command_s = 5.0  # a long command: in flight when the link drops
    cid = await app1.dwell(5.0)
    await rec.wait_for(is_event("started", "arm1", cmd=cid))
    fakes["arm1"].moving = True
    fakes["arm1"].drop()
    failed = await rec.wait_for(is_event("failed", "arm1", cmd=cid))
    assert "controller link lost" in failed.reason
    await rec.wait_for(is_event("fault", "arm1", code="controller_failed", active=False))
    assert fakes["arm1"].hellos == 2
    # linked again, but arm1 says it is moving: its position is not taken, nothing released
    n2 = len(fakes["arm2"].received)
    held = await app2.dwell(0.1)
    await asyncio.sleep(0.4)
    assert rig.d.planner.arm("arm1").q is None
    assert len(fakes["arm2"].received) == n2 and not ended(rec, "arm2", held)
    fakes["arm1"].moving = False
    await app2.wait_done(held, timeout=TIMEOUT_S)
    assert rig.d.planner.arm("arm1").q is not None


async def test_controller_restart_renumbers_its_feedback(
    fakes: dict[str, FakeController], rig_factory: Callable[..., Rig]
) -> None:
    """A controller that comes back after a restart numbers its reports from 0 again: its
    feedback must count as new (seq is per connection), not as stale duplicates."""
    fakes["arm1"].seq = 1_000_000  # a controller that has been up for a long time
    rig = rig_factory(speed=1.0)
    await rig.start({arm: ("127.0.0.1", f.port) for arm, f in fakes.items()})
    rec = await rig.recorder()
    app = await rig.app("arm1")
    await app.wait_done(await app.dwell(0.1), timeout=TIMEOUT_S)
    fakes["arm1"].command_s = 5.0
    cid = await app.dwell(5.0)  # in flight when the controller goes: position unknown after
    await rec.wait_for(is_event("started", "arm1", cmd=cid))
    fakes["arm1"].drop()
    fakes["arm1"].seq = 0  # rebooted
    fakes["arm1"].command_s = 0.05
    await rec.wait_for(is_event("failed", "arm1", cmd=cid))
    await rec.wait_for(is_event("fault", "arm1", code="controller_failed", active=False))
    await rig.wait_ready(timeout=2.0)
    await app.wait_done(await app.dwell(0.1), timeout=TIMEOUT_S)
    await asyncio.sleep(2 * rig.d.planner.stale_after)
    assert not [e for e in rec.of("fault", "arm1", code="stale_feedback") if e.active]


async def test_controller_refusal_fails_the_command(
    fakes: dict[str, FakeController], rig_factory: Callable[..., Rig]
) -> None:
    rig = rig_factory(speed=1.0)
    await rig.start({arm: ("127.0.0.1", f.port) for arm, f in fakes.items()})
    app = await rig.app("arm1")
    fakes["arm1"].refuse = "servo is off"
    cid = await app.dwell(0.1)
    with pytest.raises(CommandFailed) as err:
        await app.wait_done(cid, timeout=TIMEOUT_S)
    assert "servo is off" in err.value.event.reason
    fakes["arm1"].refuse = None
    await rig.wait_ready()
    await app.wait_done(await app.dwell(0.1), timeout=TIMEOUT_S)


async def test_controller_bad_input(
    fakes: dict[str, FakeController], rig_factory: Callable[..., Rig]
) -> None:
    """A controller that misbehaves: bad lines are ignored; an over-long line drops the link,
    which comes back; the arm is usable afterwards and nothing ran unseen."""
    rig = rig_factory(speed=1.0)
    await rig.start({arm: ("127.0.0.1", f.port) for arm, f in fakes.items()})
    rec = await rig.recorder()
    app = await rig.app("arm1")
    fake = fakes["arm1"]
    fake.inject(
        b"not json\n[1]\n"
        b'{"v":1,"op":"reportFeedback","t":0,"seq":999999,"pos":[0,NaN,0,0,0,0]}\n'
        b'{"v":1,"op":"reportDone","t":0,"cmd":"never-sent"}\n'
        b'{"v":1,"re":"nobody-asked","rc":0,"code":"OK"}\n'
    )
    await app.wait_done(await app.dwell(0.1), timeout=TIMEOUT_S)
    assert fake.hellos == 1 and not rec.of("fault", "arm1")
    fake.inject(b'{"v":1,"op":"reportFeedback","pad":"' + b"x" * (1 << 17) + b'"}\n')
    await rec.wait_for(is_event("fault", "arm1", code="controller_failed", active=True))
    await rec.wait_for(is_event("fault", "arm1", code="controller_failed", active=False))
    await rig.wait_ready()
    await app.wait_done(await app.dwell(0.1), timeout=TIMEOUT_S)
    assert fake.hellos == 2
    assert await rec.settled() == {}


# -------------------------------------------------------------------------- shutdown
async def test_graceful_shutdown(rig: Rig) -> None:
    rec = await rig.recorder()
    app1, app2 = await rig.app("arm1"), await rig.app("arm2")
    ids = await queue_moves(app1, "arm1", ["C12", "C13", "C14"])
    idle_ok = await app2.dwell(0.1)
    await app2.wait_done(idle_ok, timeout=TIMEOUT_S)
    await rec.wait_for(is_event("started", "arm1", cmd=ids[0]))
    stopping = asyncio.create_task(rig.shutdown_daemon(drain_timeout=20.0))
    await asyncio.sleep(0)  # tier 1 and 2 happen at once
    # new commands are refused, new connections too
    with pytest.raises(CommandRefused) as err:
        await app2.dwell(0.1)
    assert err.value.code == "shutting_down" and err.value.rc == -108
    with pytest.raises((OSError, ConnectionLost, TimeoutError, CommandRefused)):
        await rig.app("arm2", connect_timeout=2.0)
    # queued commands fail with a reason; the one in flight finishes
    for cid in ids[1:]:
        failed = await rec.wait_for(is_event("failed", "arm1", cmd=cid))
        assert "shutting_down" in failed.reason
    await rec.wait_for(is_event("done", "arm1", cmd=ids[0]), timeout=20.0)
    await asyncio.wait_for(stopping, 20.0)
    assert rig.d.stopped.is_set()
    # every session was told why before it closed
    closing = rec.of("closing")
    assert closing and closing[0].code == "shutting_down"
    for c in (app1, app2):
        with pytest.raises(ConnectionLost, match="shutting_down"):
            await c.getState()
    assert not any(link.connected for link in rig.d.links.values())
    assert await rec.settled() == {}
    assert rig.sim is not None
    summary = await rig.sim.stop()
    assert summary["arms"]["arm1"]["commands_done"] == 1
    assert summary["arms"]["arm1"]["commands_failed"] == 0
    assert np.isfinite(summary["sim_time_s"])
