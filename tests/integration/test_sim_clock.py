"""The contract between ``SimServer._run`` (the simulator's wall-clock loop) and
``RealtimeSim.advance``: whenever the loop's condition says a sampling instant is due, advancing
to the loop's target must simulate it; otherwise the loop spins without progress.

Both count due instants in steps (``cospace.sim_backend.mli_server.next_chunk``); an earlier loop
that compared seconds with a 1e-9 s tolerance spun forever when the clock landed just short of one.
"""

from __future__ import annotations

import pytest

from cospace.robots.cell import CellConfig
from cospace.sim_backend.mli_server import SimServer, next_chunk


@pytest.mark.parametrize("short_by_s", [0.0, 5e-11, 5e-10, 1e-6])
def test_a_due_sampling_instant_is_simulated(paper_cell: CellConfig, short_by_s: float) -> None:
    srv = SimServer(paper_cell, speed=20.0, ports={"arm1": 0, "arm2": 0})
    sim, dt = srv.sim, srv.sim.dt
    sim.advance(9 * dt)
    target = 10 * dt - short_by_s  # the loop's clock, a hair before the 10th instant
    until = next_chunk(sim.t, target, dt)
    if until is None:  # not due yet (by advance's own count): the loop sleeps, it does not spin
        assert short_by_s > 0.0
        return
    before = sim.t
    sim.advance(until)
    assert sim.t > before, "no progress: SimServer._run would call advance forever"
    assert next_chunk(sim.t, target, dt) is None
