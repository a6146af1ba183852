"""The full demo path over sockets: two applications run Table 3 through the daemon to the
emulated controllers; ground truth sees no collision and every command is done."""

from __future__ import annotations

import asyncio
import copy
import math
import tomllib
from collections.abc import Callable

import pytest

from cospace.clients.client import Client
from cospace.clients.scenarios.table3 import table3_program
from cospace.deploy import PAPER_CELL
from cospace.robots.cell import CellConfig, parse_cell
from cospace.server.core.methods import Guarded

from .conftest import Rig

pytestmark = pytest.mark.asyncio

GUARDED_SPEED = 5.0
"""Times real time the guarded run goes at (the others at the rig's default): the demo's.  The
feedback age is measured, so every wall millisecond a loaded host adds to a report's way counts
``GUARDED_SPEED`` times in planner time; at 10x beside a busy suite holds grew past
``deadlock_fail_s`` (10 s planner, 1 s wall) and a motion was stopped (fail closed, but a
failed command here)."""


async def run_program(client: Client, arm: str, repeats: int) -> tuple[list[int], list[int]]:
    """Send ``arm``'s Table 3 program (each run is a task), wait for every ``done``; the ids of
    the moves and of the ``taskEnd`` markers."""
    ids: list[int] = []
    ends: list[int] = []
    program = table3_program(arm, repeats)
    per_run = len(program) // repeats
    for r in range(repeats):
        await client.taskBegin(f"table3-{r}")
        for _label, pose in program[r * per_run : (r + 1) * per_run]:
            ids.append(await client.move_to_pose_mm_deg(*pose))
        ends.append(await client.taskEnd(f"table3-{r}"))
    for cid in ids:
        await client.wait_done(cid, timeout=60.0)
    for r in range(repeats):
        await client.wait_task(f"table3-{r}", timeout=10.0)
    return ids, ends


def _assert_age_measured(rig: Rig) -> None:
    """Every reply carries the controller's clock: each arm's feedback age is measured, not
    declared (a clock mismatch, which leaves it unknown until the next round trip, fails
    closed)."""
    for arm, link in rig.d.links.items():
        assert link.round_trips >= 2, arm  # the hello, then every command and probe
        rec = rig.d.planner.arm(arm)
        age = rig.d.planner.feedback_age(rec, rig.d.now())
        assert rec.t_report is not None or rec.clock_fault, arm
        assert age >= 0.0 and (math.isfinite(age) or rec.clock_fault), (arm, age)


async def test_table3_twice_both_arms_no_collision(rig: Rig) -> None:
    rec = await rig.recorder()
    apps = [await rig.app(arm) for arm in ("arm1", "arm2")]
    ids = await asyncio.wait_for(
        asyncio.gather(*(run_program(c, c.arm or "", 2) for c in apps)), 60.0
    )
    assert rig.sim is not None
    summary = await rig.sim.stop()
    assert summary["collisions"] == 0, summary
    for arm, (arm_ids, _ends) in zip(("arm1", "arm2"), ids, strict=True):
        assert summary["arms"][arm]["commands_failed"] == 0
        done = [e.cmd for e in rec.of("done", arm)]
        assert done == arm_ids  # each once, in order
        assert summary["arms"][arm]["commands_done"] >= len(arm_ids)
        assert not rec.of("failed", arm) and not rec.of("rejected", arm)
        assert [e.task for e in rec.of("taskDone", arm)] == ["table3-0", "table3-1"]
        assert rig.d.request_ids[arm] == {}, "wire ids of finished commands are forgotten"
    assert await rec.settled(ignore={e for _ids, ends in ids for e in ends}) == {}
    # the planner coordinated: at least one arm had to wait for the shared middle (C12/C22)
    assert rec.of("waiting") or any(e.origin != "app" for e in rec.of("started"))
    assert rig.d.planner.check_invariants() == []
    _assert_age_measured(rig)


def _slow_holding_paper_cell() -> CellConfig:
    """The paper cell declaring a hold latency of 0.5 s where its emulated controllers hold
    within 0.1 s (their true stop data, ``emulated_stop``).

    The rig runs the cell 10x faster than real time on a shared event loop, so a hold reaches
    the emulator late by the loop's scheduling delay times 10: 20 ms on a loaded host is 0.2 s
    of cell time, and the guard, which checks every held arm against the declared data, then
    rightly stops an arm that holds later than its cell declares (seen under CI load with the
    paper's 0.1 s).  Declaring more than the controller does keeps the basis sound."""
    data = tomllib.loads(PAPER_CELL.read_text(encoding="utf-8"))
    for arm in data["arms"]:
        arm["emulated_stop"] = copy.deepcopy(arm["stop"])
        arm["stop"]["hold_latency_s"] = 0.5
    return parse_cell(data, "paper-slow-hold")


async def test_table3_twice_guarded_over_sockets(rig_factory: Callable[..., Rig]) -> None:
    """Method ``guarded`` through the daemon: movement authorities, holds and resumes go to the
    simulator as ``setMovementAuthority`` / ``pause`` / ``resume``; no collision, every command
    done, at least one guarded release, no authority ever passed."""
    rig = await rig_factory(
        method="guarded", config=_slow_holding_paper_cell(), speed=GUARDED_SPEED
    ).start()
    rec = await rig.recorder()
    apps = [await rig.app(arm) for arm in ("arm1", "arm2")]
    ids = await asyncio.wait_for(
        asyncio.gather(*(run_program(c, c.arm or "", 2) for c in apps)), 60.0
    )
    method = rig.d.planner.method
    assert isinstance(method, Guarded) and method.guard_stats.guarded_releases >= 1
    assert rig.sim is not None
    overrun = max(c.max_overrun for c in rig.sim.sim.arm_controllers.values())
    summary = await rig.sim.stop()
    assert summary["collisions"] == 0, summary
    assert overrun <= 1e-6
    for arm, (arm_ids, _ends) in zip(("arm1", "arm2"), ids, strict=True):
        assert [e.cmd for e in rec.of("done", arm)] == arm_ids
        assert not rec.of("failed", arm) and not rec.of("rejected", arm)
    assert rig.d.planner.check_invariants() == []
    _assert_age_measured(rig)
