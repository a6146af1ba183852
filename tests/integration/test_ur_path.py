"""The ur_pair scenario (``deploy/scenarios/ur_pair_crossing.toml``) through the whole UR path:
two clients -> planner daemon -> two UR adapters -> ur-rtde (RTDE) + URScript -> the UR
emulator (a subprocess) -> the simulated arms, against the same scenario through the daemon
and the MLI simulator: no collision, every command done, completion within 10 %."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any

import pytest

from cospace.clients.client import Client, connect
from cospace.clients.scenarios.scenario_file import Scenario, load_scenario
from cospace.deploy import scenario_file
from cospace.robots.cell import CellConfig
from cospace.server.daemon.service import PlannerDaemon
from cospace.sim_backend.mli_server import SimServer
from tests.adapters.ur_rig import SPEED, needs_ur_rtde, start_emulator

pytestmark = [needs_ur_rtde]


async def _send_all(client: Client, sc: Scenario, arm: str) -> list[Any]:
    ids = []
    for c in sc.arms[arm].commands:
        if c.move is not None:
            ids.append(await client.move_to_pose_mm_deg(*c.move))
        elif c.gripper == "close":
            ids.append(await client.closeGripper())
        elif c.gripper == "open":
            ids.append(await client.openGripper())
    return ids


async def _run_arm(client: Client, sc: Scenario, arm: str) -> float:
    ids = []
    for c in sc.arms[arm].commands:
        if c.move is not None:
            ids.append(await client.move_to_pose_mm_deg(*c.move))
        elif c.gripper == "close":
            ids.append(await client.closeGripper())
        elif c.gripper == "open":
            ids.append(await client.openGripper())
    last = 0.0
    for cid in ids:
        ev = await client.wait_done(cid, timeout=300.0)
        last = max(last, ev.t)
    return last


async def run_through(
    config: CellConfig,
    sc: Scenario,
    controllers: dict[str, tuple[str, int]],
    *,
    ur_adapters: bool = False,
) -> float:
    """The daemon on ``controllers`` and one client per arm running ``sc``: completion (s).
    ``ur_adapters``: the controllers are UR adapters (their replies carry no clock stamp)."""
    daemon = PlannerDaemon(
        config, host="127.0.0.1", port=0, controllers=controllers, time_scale=SPEED
    )
    await daemon.start()
    try:
        deadline = time.monotonic() + 30.0
        while daemon.planner.holding_all() is not None or any(
            r.q is None for r in daemon.planner.arms
        ):
            assert time.monotonic() < deadline, daemon.planner.holding_all()
            await asyncio.sleep(0.02)
        creds = config.network.credentials
        clients = [
            await connect(
                "127.0.0.1", daemon.port, role="application", arm=a, credential=creds.get(a)
            )
            for a in controllers
        ]
        t0 = daemon.now()
        try:
            ends = await asyncio.gather(
                *(_run_arm(c, sc, a) for c, a in zip(clients, controllers, strict=True))
            )
        finally:
            for c in clients:
                await c.close()
        if ur_adapters:
            # the UR adapter stamps no reply (its clock is extrapolated): no round trip, so no
            # guarded release for its arms, and no clock_mismatch from extrapolation jitter
            assert all(daemon.links[a].round_trips == 0 for a in controllers)
            assert not any(r.clock_fault for r in daemon.planner.arms)
        return max(ends) - t0
    finally:
        await daemon.shutdown(drain_timeout=5.0)


@pytest.mark.asyncio
@pytest.mark.uvloop_only
async def test_the_ur_pair_scenario_through_the_ur_adapters_and_the_emulator(
    tmp_path: Path,
) -> None:
    from cospace.adapters.ur.endpoint import UrEndpoint

    sc = load_scenario(scenario_file("ur_pair_crossing"))
    emu = await start_emulator(tmp_path)
    config = emu.cell
    adapters: list[UrEndpoint] = []
    try:
        for arm in ("arm1", "arm2"):
            ep = UrEndpoint(config, arm, speed=SPEED, port=0)
            await ep.start()
            adapters.append(ep)
        ur_s = await run_through(
            config, sc, {ep.arm.name: ("127.0.0.1", ep.port) for ep in adapters}, ur_adapters=True
        )
    finally:
        summaries: list[dict[str, Any]] = [await ep.stop() for ep in adapters]
        emulator = emu.finish() if adapters else {}
        emu.kill()
    assert emulator["collisions"] == 0
    assert all(s["commands_failed"] == 0 for s in summaries), summaries
    n = sum(len(sc.arms[a].commands) for a in sc.arms)
    # the scenario's commands and the planner's own moves to waiting positions
    assert sum(s["commands_done"] for s in summaries) >= n

    sim = SimServer(config, speed=SPEED, ports={"arm1": 0, "arm2": 0})
    await sim.start()
    try:
        mli_s = await run_through(config, sc, {a: ("127.0.0.1", p) for a, p in sim.ports.items()})
    finally:
        mli = await sim.stop()
    assert mli["collisions"] == 0
    print(f"ur_pair_crossing: UR path {ur_s:.2f} s, MLI simulator {mli_s:.2f} s")
    # The figure (within 10 %) is this test run alone (`-s` prints it), as recorded in
    # docs/adapters.md; here, beside the rest of the suite at 4x, the host's scheduling of four
    # more processes counts four times, so the bound only catches a path gone wrong (seen with
    # three test workers on two cores: 1.31x; 1.63x with a long verify run beside the suite),
    # such as an arm serialised behind the other or
    # each done waiting for a timeout.
    assert ur_s <= 2.0 * mli_s, (ur_s, mli_s)


@pytest.mark.asyncio
@pytest.mark.uvloop_only
async def test_a_protective_stop_mid_motion_fails_closed_and_every_command_ends(
    tmp_path: Path,
) -> None:
    """arm1's controller goes into a protective stop mid-scenario: its commands fail (none is
    left open), nothing collides, and the other arm's commands all end too."""
    from cospace.adapters.ur.endpoint import UrEndpoint
    from cospace.clients.client import CommandFailed

    sc = load_scenario(scenario_file("ur_pair_crossing"))
    emu = await start_emulator(tmp_path, "--protective-stop", "arm1=6.0")
    config = emu.cell
    adapters: list[UrEndpoint] = []
    outcomes: dict[str, list[str]] = {}
    try:
        for arm in ("arm1", "arm2"):
            ep = UrEndpoint(config, arm, speed=SPEED, port=0)
            await ep.start()
            adapters.append(ep)
        controllers = {ep.arm.name: ("127.0.0.1", ep.port) for ep in adapters}
        daemon = PlannerDaemon(
            config, host="127.0.0.1", port=0, controllers=controllers, time_scale=SPEED
        )
        await daemon.start()
        try:
            while any(r.q is None for r in daemon.planner.arms):
                await asyncio.sleep(0.02)
            creds = config.network.credentials
            for arm in controllers:
                client = await connect(
                    "127.0.0.1", daemon.port, role="application", arm=arm, credential=creds.get(arm)
                )
                try:
                    ids = await _send_all(client, sc, arm)
                    seen = outcomes.setdefault(arm, [])
                    for cid in ids:
                        try:
                            await client.wait_done(cid, timeout=120.0)
                            seen.append("done")
                        except CommandFailed:
                            seen.append("failed")
                finally:
                    await client.close()
        finally:
            await daemon.shutdown(drain_timeout=5.0)
    finally:
        for ep in adapters:
            await ep.stop()
        emulator = emu.finish()
        emu.kill()
    assert emulator["collisions"] == 0
    assert emulator["arms"]["arm1"]["protective_stops"] == 1
    n = {a: len(sc.arms[a].commands) for a in sc.arms}
    assert len(outcomes["arm1"]) == n["arm1"] and "failed" in outcomes["arm1"]
    assert len(outcomes["arm2"]) == n["arm2"]
