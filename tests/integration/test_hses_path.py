"""Table 3 through the whole Yaskawa path: two clients -> planner daemon -> two Yaskawa
adapters -> yrcom -> UDP -> the HSES emulator -> the simulated arms (``cospace demo
--controllers hses``): no collision, and the completion within 10 % of the lockstep run."""

from __future__ import annotations

import pytest

from cospace.robots.cell import load_cell
from cospace.server.cli.demo_cmd import demo_hses
from cospace.server.harness.table4 import run_table4


@pytest.mark.asyncio
@pytest.mark.uvloop_only
async def test_table3_through_the_yaskawa_adapters_and_the_hses_emulator() -> None:
    cell = load_cell("paper_hses")
    # 2x real time: every stall of the one event loop (emulator, adapters, daemon, clients)
    # costs its length times the speed in simulated time; at 3x beside the whole suite on two
    # cores one run came out 1.16x the lockstep makespan
    result = await demo_hses(cell, "allocation", 2.0)
    assert result["collisions"] == 0
    assert all(a["commands_failed"] == 0 for a in result["adapters"])
    # 16 application moves (Table 3 twice) plus the planner's own waiting-position and
    # step-aside moves, whose number follows the timing over real sockets (21 in lockstep)
    assert sum(a["commands_done"] for a in result["adapters"]) >= 16
    _, lockstep = run_table4(cell, methods=("allocation",))
    assert result["completion_s"] <= 1.10 * lockstep["allocation"].makespan
