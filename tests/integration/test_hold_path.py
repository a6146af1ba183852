"""The daemon's share of a hold of a *moving* arm, over loopback TCP: the relay workload
(``server/harness/relay_workload.py``) makes the guard hold arms that are on their way, and
``bench latency --hold-path`` times each from the input that made it due to the ``pause``
written."""

from __future__ import annotations

import tomllib

import pytest

from cospace.clients.scenarios.scenario_file import parse_scenario
from cospace.deploy import PAPER_CELL
from cospace.robots.cell import load_cell
from cospace.server.cli.demo_cmd import demo, hold_path_lines
from cospace.server.core.actions import Action, Hold, Release
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import make_method
from cospace.server.harness.lockstep_run import run_programs
from cospace.server.harness.relay_workload import relay_plans, relay_scenario_toml
from cospace.server.harness.scenario_run import prepare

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


def test_the_relay_holds_arms_on_their_way_in_lockstep() -> None:
    """The point of the workload, shown where time is exact: holds of arms already moving (not
    sent with their release), in every turn of each arm."""
    config = load_cell(PAPER_CELL)
    sc = parse_scenario(tomllib.loads(relay_scenario_toml(TURNS)))
    prep = prepare(sc, config=config, cell=CellModel(config))
    released: dict[str, float] = {}
    holds: list[tuple[str, bool]] = []

    def on_action(act: Action, now: float) -> None:
        if isinstance(act, Release):
            released[act.arm] = now
        elif isinstance(act, Hold):
            holds.append((act.arm, released.get(act.arm) != now))

    r = run_programs(
        config,
        prep.cell,
        make_method("guarded"),
        prep.programs,
        prep.q_start,
        start_times=prep.start_times,
        t_max=300.0,
        on_action=on_action,
    )
    assert r.completed and r.collisions == 0 and r.invariant_violations == 0
    on_the_way = [arm for arm, moving in holds if moving]
    assert len(on_the_way) >= 2 * TURNS - 1, holds
    assert {"arm1", "arm2"} <= set(on_the_way)


@pytest.mark.asyncio
async def test_the_relay_over_tcp_times_the_daemons_share_of_each_hold() -> None:
    """Over TCP (the demo's processes) every pause is timed; which kind it is depends on the
    host (on a loaded one the guard's measured cadence widens its envelope, and the holds go
    out with their release), so only the accounting is asserted here."""
    config = load_cell(PAPER_CELL)
    out = await demo(config, PAPER_CELL, "guarded", SPEED, True, "relay", TURNS)
    assert out["collisions"] == 0 and out["workload"] == "relay"
    h = out["daemon_hold_path"]
    assert sum(h["pauses"].values()) >= 2 * TURNS - 1, h
    for kind, n in h["pauses"].items():
        if kind != "at_release" and n:
            v = h["input_to_pause_us"][kind]
            assert 0.0 < v["p50"] <= v["p99"] <= v["max"]
    lines = hold_path_lines(h)
    assert lines and any("pause(s)" in line for line in lines)
