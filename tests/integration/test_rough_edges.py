"""The newcomer's rough edges of issue 13, over a live daemon and simulator: the arm's own soft
limits, absurd coordinates, a step-aside that ends, and a hello without a credential."""

from __future__ import annotations

import asyncio
import warnings

import pytest

from cospace.clients.client import CommandRefused
from cospace.server.cli.client_cmd import EXIT_REFUSED, amain

from .conftest import TIMEOUT_S, Rig, is_event

pytestmark = pytest.mark.asyncio

TOOL_DOWN = [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0]]


def carpos(x: float, y: float, z: float) -> dict[str, object]:
    rows = [list(r) for r in TOOL_DOWN]
    rows[0][3], rows[1][3], rows[2][3] = x, y, z
    return {"carPos": rows}


async def test_soft_limits_are_the_arms_own_reach_and_bound_what_is_accepted(rig: Rig) -> None:
    app1 = await rig.app("arm1")
    x, y, z = await app1.getSoftLimitCartesian()
    lo, hi = rig.cell.reach_box(0)
    assert (x.lower, y.lower, z.lower) == pytest.approx(tuple(lo))
    assert (x.upper, y.upper, z.upper) == pytest.approx(tuple(hi))
    assert y.lower < -0.45, "arm1's own side reaches beyond the common box (y >= -0.15 m)"
    # a move to y = -0.45 m (arm1's side) is accepted and done: inside the answered limits
    cid = await app1.move_to_pose_mm_deg(300.0, -450.0, 250.0, 0.0, 0.0, 0.0)
    await app1.wait_done(cid, timeout=TIMEOUT_S)
    # arm2's limits are its own, not arm1's
    app2 = await rig.app("arm2")
    _x2, y2, _z2 = await app2.getSoftLimitCartesian()
    assert y2.upper > 0.45 and y2.lower > y.lower


async def test_an_absurd_coordinate_is_unreachable_by_name_not_nan(rig: Rig) -> None:
    peer = await rig.raw_app("arm1")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy overflow in the daemon fails the test
        reply = await peer.request("movePTPCartesianAbs", carPoint=carpos(1e308, -0.25, 0.3))
    assert (reply["rc"], reply["code"]) == (-102, "unreachable")
    assert reply["error"]["field"] == "carPoint"
    reason = reply["error"]["reason"]
    assert "beyond the reach of arm1" in reason and "1e+308" in reason
    assert "nan" not in reason.lower()
    # and the session goes on
    assert (await peer.request("getState"))["code"] == "OK"


async def test_a_step_aside_of_an_idle_arm_ends_for_its_application(rig: Rig) -> None:
    """arm2 parks in the middle and stays idle; arm1 is sent through that place: the planner
    steps arm2 aside.  arm2's application is told it started, and then that it is done."""
    app2 = await rig.app("arm2")
    rec = await rig.recorder()
    stream = app2.events(backlog=False)
    cid = await app2.move_to_pose_mm_deg(350.0, 0.0, 200.0, 0.0, 0.0, 0.0)
    await app2.wait_done(cid, timeout=TIMEOUT_S)
    app1 = await rig.app("arm1")
    a = await app1.move_to_pose_mm_deg(350.0, 0.0, 200.0, 0.0, 0.0, 0.0)
    await app1.wait_done(a, timeout=3 * TIMEOUT_S)
    started = await rec.wait_for(is_event("started", "arm2", origin="step_aside"))
    await rec.wait_for(is_event("done", "arm2", cmd=started.cmd))
    # what arm2's own application received: the step-aside started and was done, same id
    seen = []
    async with asyncio.timeout(TIMEOUT_S):
        async for ev in stream:
            seen.append(ev)
            if getattr(ev, "event", None) == "done" and getattr(ev, "cmd", None) == started.cmd:
                break
    starts = [e for e in seen if e.event == "started" and e.origin == "step_aside"]
    assert [e.cmd for e in starts] == [started.cmd]
    assert started.cmd == started.controllerCmd and str(started.cmd).startswith("arm2:step_aside")
    assert not await rec.settled(), "every accepted command ended"


async def test_a_hello_without_a_credential_says_none_was_given(
    rig: Rig, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    peer = await rig.raw()
    reply = await peer.request("hello", role="application", arm="arm1")
    assert (reply["code"], reply["error"]["field"]) == ("unauthorized", "credential")
    assert reply["error"]["reason"].startswith("no credential given")
    reply = await peer.request("hello", role="application", arm="arm1", credential="guess")
    assert reply["error"]["reason"] == "wrong credential"
    # `cospace client state` without --cell (and no environment): says so, and where from
    monkeypatch.delenv("COSPACE_CREDENTIAL", raising=False)
    monkeypatch.delenv("COSPACE_OBSERVER_CREDENTIAL", raising=False)
    rc = await amain(["--host", "127.0.0.1", "--port", str(rig.port), "--arm", "arm1", "state"])
    err = capsys.readouterr().err
    assert rc == EXIT_REFUSED
    assert "no credential given: an observer needs the cell's credential" in err
    assert "hint: " in err and "--observer-credential, else $COSPACE_OBSERVER_CREDENTIAL" in err
    with pytest.raises(CommandRefused, match="no credential given"):
        await rig.app("arm2", credential=None)
