"""The daemon's share of a hold of a *moving* arm, over loopback TCP: the relay workload
(``server/harness/relay_workload.py``) makes the guard hold arms that are on their way, and
``bench latency --hold-path`` times each from the input that made it due to the ``pause``
written."""

from __future__ import annotations

import tomllib

import pytest

from cospace.deploy import PAPER_CELL
from cospace.robots.cell import load_cell
from cospace.server.cli.demo_cmd import demo, hold_path_lines
from cospace.server.harness.relay_workload import relay_plans, relay_scenario_toml

TURNS = 3
SPEED = 4.0


def test_the_relay_is_the_same_program_as_plans_and_as_a_scenario_file() -> None:
    data = tomllib.loads(relay_scenario_toml(TURNS))
    for arm in ("arm1", "arm2"):
        plans = relay_plans(arm, TURNS)
        moves = [c["move"] for c in data["arms"][arm]["commands"] if "move" in c]
        assert moves == [list(s.pose) for p in plans for s in p.steps if s.kind == "move"]
        ends = [c["task_end"] for c in data["arms"][arm]["commands"] if "task_end" in c]
        assert ends == [p.name for p in plans if p.name != "start"]
    with pytest.raises(ValueError, match="arm3"):
        relay_plans("arm3")


@pytest.mark.asyncio
async def test_the_relay_over_tcp_holds_moving_arms_and_times_the_daemon() -> None:
    config = load_cell(PAPER_CELL)
    out = await demo(config, PAPER_CELL, "guarded", SPEED, True, "relay", TURNS)
    assert out["collisions"] == 0
    h = out["daemon_hold_path"]
    moving = {k: n for k, n in h["pauses"].items() if k != "at_release" and n}
    assert moving, h  # the point of the workload: holds of arms on their way
    for kind in moving:
        v = h["input_to_pause_us"][kind]
        assert 0.0 < v["p50"] <= v["p99"] <= v["max"]
    assert any("of a moving arm" in line for line in hold_path_lines(h))
    assert out["workload"] == "relay"
