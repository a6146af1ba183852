"""Faults of the controller side over real sockets: a slow feedback link (1 s), and a
controller that does not follow the modelled path (joint interpolation for a straight line)."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from cospace.sim_backend.controller import PathDeviation

from .conftest import Rig, is_event, table3_X

pytestmark = pytest.mark.asyncio


async def test_slow_feedback_link_raises_no_false_fault(rig_factory: Callable[..., Rig]) -> None:
    """Reports delayed by 1 s (sim time) arrive after each ``reportDone``: the done's
    ``feedbackSeq`` makes the daemon drop them instead of seeing the arm leave its (already
    trimmed) reservation."""
    rig = await rig_factory(speed=10.0, sim_kw={"feedback_delay_s": 1.0}).start()
    assert rig.sim is not None
    rec = await rig.recorder()
    app1, app2 = await rig.app("arm1"), await rig.app("arm2")
    ids1 = [await app1.movePTPCartesianAbs(table3_X("arm1", lab)) for lab in ("C12", "C11")]
    ids2 = [await app2.movePTPCartesianAbs(table3_X("arm2", lab)) for lab in ("C22", "C21")]
    for app, ids in ((app1, ids1), (app2, ids2)):
        for cid in ids:
            await app.wait_done(cid, timeout=30.0)
    assert not rec.of("fault", code="left_reservation"), rec.of("fault")
    assert rig.d.planner.holding_all() is None
    assert (await rig.sim.stop())["collisions"] == 0


async def test_off_path_controller_is_held_over_tcp(rig_factory: Callable[..., Rig]) -> None:
    """arm1's controller moves in joint space where a straight tool line is modelled: the
    daemon raises ``left_reservation`` (every release held) and nothing collides."""
    rig = rig_factory(speed=10.0, sim_kw={"deviations": {"arm1": PathDeviation(True)}})
    await rig.start()
    assert rig.sim is not None
    rec = await rig.recorder()
    app1, app2 = await rig.app("arm1"), await rig.app("arm2")
    await app1.movePTPCartesianAbs(table3_X("arm1", "C12"))
    fault = await rec.wait_for(is_event("fault", "arm1", code="left_reservation", active=True))
    assert "releases held" in fault.reason
    assert rig.d.planner.holding_all() is not None
    held = await app2.movePTPCartesianAbs(table3_X("arm2", "C24"))
    await rec.wait_for(is_event("accepted", "arm2", cmd=held))
    assert not rec.of("started", "arm2"), "released while an arm is outside its reservation"
    assert (await rig.sim.stop())["collisions"] == 0
