"""Sessions over sockets: hello, credentials, ownership of an arm, observers, requests before
hello; a refused session stays usable and the owner is never disturbed."""

from __future__ import annotations

import asyncio

import pytest

from cospace.clients.client import CommandRefused

from .conftest import TIMEOUT_S, Rig, is_event, table3_X

pytestmark = pytest.mark.asyncio


async def test_second_application_for_owned_arm_is_not_owner(rig: Rig) -> None:
    owner = await rig.app("arm1")
    with pytest.raises(CommandRefused) as err:
        await rig.app("arm1")
    assert err.value.code == "not_owner" and err.value.field == "arm"
    # the same refusal on the wire, and the refused session may still say hello for arm2
    peer = await rig.raw()
    reply = await peer.request(
        "hello", role="application", arm="arm1", credential=rig.credential("arm1")
    )
    assert (reply["rc"], reply["code"], reply["error"]["field"]) == (-101, "not_owner", "arm")
    reply = await peer.request(
        "hello", role="application", arm="arm2", credential=rig.credential("arm2")
    )
    assert reply["code"] == "OK" and reply["session"]["arm"] == "arm2"
    # the owner was not disturbed: its command runs
    cid = await owner.dwell(0.2)
    await owner.wait_done(cid, timeout=10.0)
    # once the owner leaves, another application may own the arm
    await owner.close()
    again = await rig.app("arm1")
    await again.wait_done(await again.dwell(0.1), timeout=10.0)


async def test_observer_may_not_command(rig: Rig) -> None:
    obs = await rig.observer("arm1")
    for op, args in (
        ("movePTPJointAbs", {"jointPoints": [0.0] * 6}),
        ("dwell", {"seconds": 0.1}),
        ("closeGripper", {}),
        ("stop", {}),
        ("pause", {}),
        ("servoOFF", {}),
    ):
        with pytest.raises(CommandRefused) as err:
            await obs.call(op, **args)
        assert err.value.code == "not_owner", op
    # an observer may still read
    pos = await obs.getFeedbackPosJoint()
    assert len(pos) == 6
    assert await obs.getState() & 0x01


async def test_observer_of_every_arm_may_not_command_or_read_an_arm(rig: Rig) -> None:
    obs = await rig.observer()
    with pytest.raises(CommandRefused) as err:
        await obs.call("movePTPJointAbs", jointPoints=[0.0] * 6)
    assert err.value.code == "not_owner"
    with pytest.raises(CommandRefused) as err:
        await obs.getFeedbackPosJoint()
    assert err.value.code == "VALUE_ERR" and err.value.field == "arm"


@pytest.mark.parametrize(
    ("role", "arm", "credential", "field"),
    [
        ("application", "arm1", "guess", "credential"),
        ("application", "arm1", None, "credential"),
        ("application", "arm1", "arm2-demo-secret", "credential"),
        ("observer", None, "guess", "credential"),
        ("observer", "arm2", None, "credential"),
    ],
)
async def test_wrong_credential_is_unauthorized(
    rig: Rig, role: str, arm: str | None, credential: str | None, field: str
) -> None:
    peer = await rig.raw()
    hello = {"role": role, **({"arm": arm} if arm else {})}
    if credential is not None:
        hello["credential"] = credential
    reply = await peer.request("hello", **hello)
    assert (reply["rc"], reply["code"]) == (-100, "unauthorized")
    assert reply["error"]["field"] == field
    # still not in a session: a command is unauthorized, not executed
    reply = await peer.request("dwell", seconds=0.1)
    assert reply["code"] == "unauthorized"
    # the refused session is still usable: a right hello now works
    ok = await peer.request(
        "hello",
        role=role,
        **({"arm": arm} if arm else {}),
        credential=(
            rig.credential(arm)
            if role == "application" and arm
            else rig.config.network.observer_credential
        ),
    )
    assert ok["code"] == "OK", ok
    # a refused application hello did not take the arm
    if role == "application":
        assert rig.d.owners[arm or ""] is not None


async def test_requests_before_hello_are_unauthorized(rig: Rig) -> None:
    rec = await rig.recorder()
    peer = await rig.raw()
    for op, args in (
        ("movePTPJointAbs", {"jointPoints": [0.0] * 6}),
        ("getFeedbackPosJoint", {}),
        ("getState", {}),
        ("stop", {}),
        ("taskBegin", {"task": "t"}),
    ):
        reply = await peer.request(op, **args)
        assert (reply["rc"], reply["code"]) == (-100, "unauthorized"), (op, reply)
    assert not rec.of("accepted")
    assert rig.d.owners == {}


async def test_hello_refusals(rig: Rig) -> None:
    peer = await rig.raw()
    reply = await peer.request("hello", role="application")
    assert reply["code"] == "VALUE_ERR" and reply["error"]["field"] == "arm"
    reply = await peer.request("hello", role="application", arm="arm9", credential="x")
    assert reply["code"] == "VALUE_ERR" and reply["error"]["field"] == "arm"
    reply = await peer.request("hello", role="controller", arm="arm1")
    assert reply["code"] == "NOT_IMPLEMENTED" and reply["error"]["field"] == "role"
    reply = await peer.request(
        "hello", role="application", arm="arm1", credential=rig.credential("arm1")
    )
    assert reply["code"] == "OK"
    assert reply["session"]["arms"] == ["arm1", "arm2"]
    assert reply["session"]["maxLine"] == rig.config.network.max_line_bytes
    reply = await peer.request(
        "hello", role="application", arm="arm2", credential=rig.credential("arm2")
    )
    assert reply["code"] == "STATUS_ERR"
    assert "arm2" not in rig.d.owners


async def test_owner_gets_its_events_observer_of_other_arm_does_not(rig: Rig) -> None:
    app = await rig.app("arm1")
    rec1 = await rig.recorder("arm1")
    rec2 = await rig.recorder("arm2")
    cid = await app.dwell(0.2)
    await app.wait_done(cid, timeout=10.0)
    await rec1.wait_for(is_event("done", "arm1", cmd=cid))
    assert not [e for e in rec2.events if e.arm == "arm1"]


async def test_forwarded_requests_and_pause_resume(rig: Rig) -> None:
    app = await rig.app("arm1")
    assert await app.getActiveAlarm() == ()
    with pytest.raises(CommandRefused) as err:  # the simulator does not implement it
        await app.getMaxSpeedJoint()
    assert err.value.code == "NOT_IMPLEMENTED"
    assert len(await app.getHome()) == 6
    assert (await app.getManipInfo()).axisNum == 6
    cid = await app.movePTPCartesianAbs(table3_X("arm1", "C14"))
    await app.pause()
    await asyncio.sleep(0.3)  # 6 s of sim time: the move (~2 s) would be done by now
    assert await app.getState() & 0x02, "BUSY while paused"
    with pytest.raises(TimeoutError):
        await app.wait_done(cid, timeout=0.01)
    await app.resume()
    await app.wait_done(cid, timeout=TIMEOUT_S)


async def test_request_flood_is_rate_limited(rig: Rig) -> None:
    other = await rig.app("arm2")
    peer = await rig.raw_app("arm1")
    n = int(2 * rig.config.network.max_requests_per_s)
    peer.send_raw(b"".join(b'{"v":1,"id":%d,"op":"getState"}\n' % i for i in range(n)))
    codes = [(await peer.reply(i))["code"] for i in range(n)]
    assert codes.count("rate_limited") >= n // 4 and codes.count("OK") >= n // 4
    # everyone else is served meanwhile, and the flooder again after a pause
    await other.wait_done(await other.dwell(0.1), timeout=TIMEOUT_S)
    await asyncio.sleep(0.2)
    assert (await peer.request("getState"))["code"] == "OK"
