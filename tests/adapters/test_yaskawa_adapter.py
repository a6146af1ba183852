"""The Yaskawa adapter against the HSES emulator over UDP loopback, driven through its MLI
endpoint over TCP: each op's mapping, completion, faults, a lossy network."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from cospace.protocol.convert import X_to_carpos
from tests.sim_backend.conftest import TOOL_DOWN_HOME

from .conftest import Peer, Rig


def joint_target(dq0: float) -> list[float]:
    q = TOOL_DOWN_HOME.copy()
    q[0] += dq0
    return [float(v) for v in q]


@pytest.mark.asyncio
async def test_a_joint_move_is_a_pulse_move_done_at_the_target(rig: Rig) -> None:
    peer = await Peer.connect(rig.adapter.port)
    target = joint_target(0.3)
    reply = await peer.request("movePTPJointAbs", jointPoints=target)
    assert reply["rc"] == 0
    rid = reply["re"]
    done = await peer.until(lambda msg: msg.get("op") in ("reportDone", "reportFailed"))
    assert done["op"] == "reportDone" and done["cmd"] == rid
    fb = [msg for msg in peer.seen if msg.get("op") == "reportFeedback"]
    assert fb[-1]["seq"] == done["feedbackSeq"]
    assert fb[-1]["pos"] == pytest.approx(target, abs=1e-3)
    seqs = [msg["seq"] for msg in fb]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert rig.robot.moves_accepted == 1
    assert np.allclose(rig.emulator.sim.q("arm1"), target, atol=1e-3)
    await peer.close()


async def _at_rest(rig: Rig, arm: str, timeout_s: float = 10.0) -> float:
    """Joint 1 of ``arm`` (rad) once two readings 0.2 s of wall time apart agree."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    last = rig.emulator.sim.q(arm)[0]
    while True:
        await asyncio.sleep(0.2)
        q = rig.emulator.sim.q(arm)[0]
        if q == last:
            return float(q)
        assert loop.time() < deadline, f"{arm} still moving {timeout_s} s after the pause"
        last = q


def ended(msg: dict[str, object]) -> bool:
    return msg.get("op") in ("reportDone", "reportFailed")


@pytest.mark.asyncio
async def test_a_cartesian_move_on_a_linear_arm_is_a_straight_line(rig: Rig) -> None:
    from cospace.robots.fk import ToolFk

    peer = await Peer.connect(rig.adapter.port)
    arm = rig.cell.arm("arm1")
    fk = ToolFk(arm.model)
    X0 = arm.X_WB @ fk.X_BT(TOOL_DOWN_HOME)
    X1 = X0.copy()
    X1[:3, 3] += [0.0, 0.08, -0.06]
    reply = await peer.request("movePTPCartesianAbs", carPoint=X_to_carpos(X1).model_dump())
    assert reply["rc"] == 0, reply
    done = await peer.until(ended)
    assert done["op"] == "reportDone"
    tool = [
        (arm.X_WB @ fk.X_BT(np.asarray(msg["pos"])))[:3, 3]
        for msg in peer.seen
        if msg.get("op") == "reportFeedback"
    ]
    u = (X1[:3, 3] - X0[:3, 3]) / np.linalg.norm(X1[:3, 3] - X0[:3, 3])
    off_line = [np.linalg.norm(np.cross(p - X0[:3, 3], u)) for p in tool]
    assert max(off_line) < 0.5e-3  # a tool line, not a joint-space line
    assert np.linalg.norm(tool[-1] - X1[:3, 3]) < 0.1e-3
    await peer.close()


@pytest.mark.asyncio
async def test_pause_holds_resume_continues_stop_ends_with_failed(rig: Rig) -> None:
    peer = await Peer.connect(rig.adapter.port)
    target = joint_target(0.9)
    first = await peer.request("movePTPJointAbs", jointPoints=target)
    queued = await peer.request("movePTPJointAbs", jointPoints=joint_target(0.0))
    await asyncio.sleep(0.4)  # past the command overhead: moving
    assert (await peer.request("pause"))["rc"] == 0
    # the ramp-only stop takes accel_time_s = 1 s of sim time; on a loaded host the hold can
    # reach the emulator late (yrcom retries a UDP request whose answer is missing), so wait
    # for the arm to be at rest rather than a fixed time
    q_held = await _at_rest(rig, "arm1")
    await asyncio.sleep(0.3)
    assert rig.emulator.sim.q("arm1")[0] == q_held and TOOL_DOWN_HOME[0] < q_held < target[0]
    assert not any(ended(msg) for msg in peer.seen)
    assert (await peer.request("resume"))["rc"] == 0
    await asyncio.sleep(0.3)
    assert rig.emulator.sim.q("arm1")[0] > q_held
    assert (await peer.request("stop"))["rc"] == 0
    while sum(ended(msg) for msg in peer.seen) < 2:
        await peer.read()
    failed = [msg for msg in peer.seen if ended(msg)]
    assert {f["cmd"] for f in failed} == {first["re"], queued["re"]}
    assert all(f["op"] == "reportFailed" and f["reason"] == "stopped" for f in failed)
    q_stop = rig.emulator.sim.q("arm1")[0]
    assert q_held < q_stop < target[0]
    # the move instruction is gone: the arm stays, and takes the next command
    await asyncio.sleep(0.3)
    assert rig.emulator.sim.q("arm1")[0] == q_stop and rig.robot.move_id is None
    again = await peer.request("movePTPJointAbs", jointPoints=joint_target(0.1))
    done = await peer.until(ended)
    assert done["op"] == "reportDone" and done["cmd"] == again["re"]
    await peer.close()


@pytest.mark.asyncio
async def test_a_move_right_after_servo_off_is_refused(rig: Rig) -> None:
    """No poll has shown the servo off yet: the move is refused all the same."""
    peer = await Peer.connect(rig.adapter.port)
    assert (await peer.request("servoOFF"))["rc"] == 0
    refused = await peer.request("movePTPJointAbs", jointPoints=joint_target(0.1))
    assert refused["code"] == "NOT_SV_ON_ERR"
    assert (await peer.request("servoON"))["rc"] == 0
    await peer.close()


@pytest.mark.asyncio
async def test_servo_off_refuses_motions_and_ends_the_one_under_way(rig: Rig) -> None:
    peer = await Peer.connect(rig.adapter.port)
    moving = await peer.request("movePTPJointAbs", jointPoints=joint_target(0.9))
    await asyncio.sleep(0.4)
    assert (await peer.request("servoOFF"))["rc"] == 0
    failed = await peer.until(ended)
    assert failed["op"] == "reportFailed" and failed["cmd"] == moving["re"]
    await peer.until(lambda msg: msg.get("op") == "reportFeedback")
    await peer.until(lambda msg: msg.get("op") == "reportFeedback")
    refused = await peer.request("movePTPJointAbs", jointPoints=joint_target(0.1))
    assert refused["code"] == "NOT_SV_ON_ERR"
    state = await peer.request("getState")
    assert not state["state"] & 0x01
    assert (await peer.request("servoON"))["rc"] == 0
    await peer.until(lambda msg: msg.get("op") == "reportFeedback")
    await peer.until(lambda msg: msg.get("op") == "reportFeedback")
    ok = await peer.request("movePTPJointAbs", jointPoints=joint_target(0.1))
    assert ok["rc"] == 0
    assert (await peer.until(ended))["op"] == "reportDone"
    await peer.close()


@pytest.mark.asyncio
async def test_an_alarm_mid_motion_is_a_fault_with_code_and_text(rig: Rig) -> None:
    peer = await Peer.connect(rig.adapter.port)
    moving = await peer.request("movePTPJointAbs", jointPoints=joint_target(0.9))
    await asyncio.sleep(0.4)
    rig.emulator.raise_alarm("arm1", 4315, "COLLISION DETECT")
    fault = await peer.until(lambda msg: msg.get("op") == "reportFault")
    assert fault["active"] and fault["code"] == "alarm"
    assert "4315" in fault["reason"] and "COLLISION DETECT" in fault["reason"]
    failed = await peer.until(ended)
    assert failed["op"] == "reportFailed" and failed["cmd"] == moving["re"]
    assert "4315" in failed["reason"]
    alarms = await peer.request("getActiveAlarm")
    assert alarms["alarms"][0]["code"] == 4315
    mark = len(peer.seen)
    assert (await peer.request("clearAlarms"))["rc"] == 0
    assert (await peer.request("servoON"))["rc"] == 0  # sent after the reset: goes after it
    # the reset's report can come before servoON's reply (read while waiting for it)
    cleared = await peer.since(mark, lambda msg: msg.get("op") == "reportFault")
    assert not cleared["active"]
    await peer.until(lambda msg: msg.get("op") == "reportFeedback")
    await peer.until(lambda msg: msg.get("op") == "reportFeedback")
    assert (await peer.request("getState"))["state"] & 0x01  # servo on again
    assert not [msg for msg in peer.seen if msg.get("code") == "controller_refused"]
    await peer.close()


@pytest.mark.asyncio
async def test_movement_authorities_are_refused(rig: Rig) -> None:
    peer = await Peer.connect(rig.adapter.port)
    reply = await peer.request(
        "setMovementAuthority", cmdId="x", limit=0.5, qLimit=joint_target(0.1), ttl=1.0
    )
    assert reply["code"] == "NOT_IMPLEMENTED" and "watchdog" in reply["error"]["reason"]
    await peer.close()


@pytest.mark.asyncio
async def test_the_gripper_is_the_cells_io_byte(rig: Rig) -> None:
    peer = await Peer.connect(rig.adapter.port)
    close = await peer.request("closeGripper")
    assert close["rc"] == 0
    done = await peer.until(ended)
    assert done["op"] == "reportDone" and rig.robot.io[2701] == 1
    await peer.request("openGripper")
    await peer.until(ended)
    assert rig.robot.io[2701] == 0
    await peer.close()


@pytest.mark.asyncio
async def test_ten_percent_loss_and_duplicated_datagrams_lose_and_double_nothing() -> None:
    from cospace.robots.fk import ToolFk
    from cospace.sim_backend.hses.server import UdpFaults

    from .conftest import make_rig

    faults = UdpFaults(loss=0.1, duplicate=0.1, delay_s=0.001, jitter_s=0.004, seed=11)
    r = await make_rig(faults)
    try:
        peer = await Peer.connect(r.adapter.port)
        arm = r.cell.arm("arm1")
        fk = ToolFk(arm.model)
        X = arm.X_WB @ fk.X_BT(TOOL_DOWN_HOME)
        X[:3, 3] += [0.0, 0.05, -0.04]
        moves: list[tuple[str, dict[str, object]]] = [
            ("movePTPJointAbs", {"jointPoints": joint_target(0.25)}),
            ("movePTPJointAbs", {"jointPoints": joint_target(-0.1)}),
            ("movePTPCartesianAbs", {"carPoint": X_to_carpos(X).model_dump()}),
            ("movePTPJointAbs", {"jointPoints": joint_target(0.05)}),
        ]
        ids = []
        for op, fields in moves:
            reply = await peer.request(op, **fields)
            assert reply["rc"] == 0
            ids.append(reply["re"])
        while sum(ended(msg) for msg in peer.seen) < len(ids):
            await peer.read()
        ends = [msg for msg in peer.seen if ended(msg)]
        assert [e["cmd"] for e in ends] == ids  # each exactly once, in order
        assert all(e["op"] == "reportDone" for e in ends)
        # each done came when the reported position was at that move's target
        by_seq = {msg["seq"]: msg for msg in peer.seen if msg.get("op") == "reportFeedback"}
        for (op, fields), e in zip(moves, ends, strict=True):
            pos = np.asarray(by_seq[e["feedbackSeq"]]["pos"])
            if op == "movePTPJointAbs":
                assert np.allclose(pos, fields["jointPoints"], atol=2e-3)
            else:
                assert np.linalg.norm((arm.X_WB @ fk.X_BT(pos))[:3, 3] - X[:3, 3]) < 0.2e-3
        await asyncio.sleep(0.3)
        assert np.allclose(r.emulator.sim.q("arm1"), joint_target(0.05), atol=1e-3)
        assert r.emulator.datagrams_lost > 0 and r.emulator.datagrams_duplicated > 0
        assert r.adapter.driver.worker.timeouts > 0
        await peer.close()
    finally:
        await Peer.abort_all()
        await r.adapter.stop()
        await r.emulator.stop()


@pytest.mark.asyncio
async def test_pause_resume_and_stop_through_a_lossy_network() -> None:
    from cospace.sim_backend.hses.server import UdpFaults

    from .conftest import make_rig

    faults = UdpFaults(loss=0.1, duplicate=0.1, delay_s=0.001, jitter_s=0.004, seed=5)
    r = await make_rig(faults)
    try:
        peer = await Peer.connect(r.adapter.port)
        target = joint_target(0.6)
        first = await peer.request("movePTPJointAbs", jointPoints=target)
        await asyncio.sleep(0.35)
        assert (await peer.request("pause"))["rc"] == 0
        q_held = await _at_rest(r, "arm1")
        assert q_held < target[0] - 0.05 and not any(ended(msg) for msg in peer.seen)
        assert (await peer.request("resume"))["rc"] == 0
        done = await peer.until(ended)
        assert done["op"] == "reportDone" and done["cmd"] == first["re"]
        assert r.emulator.sim.q("arm1")[0] == pytest.approx(target[0], abs=1e-3)
        second = await peer.request("movePTPJointAbs", jointPoints=joint_target(-0.2))
        await asyncio.sleep(0.4)
        assert (await peer.request("stop"))["rc"] == 0
        failed = await peer.until(ended)
        assert failed["cmd"] == second["re"] and failed["reason"] == "stopped"
        third = await peer.request("movePTPJointAbs", jointPoints=joint_target(0.0))
        done = await peer.until(ended)
        assert done["op"] == "reportDone" and done["cmd"] == third["re"]
        assert sum(ended(msg) for msg in peer.seen) == 3
        await peer.close()
    finally:
        await Peer.abort_all()
        await r.adapter.stop()
        await r.emulator.stop()
