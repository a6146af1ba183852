"""The UR adapter against the UR emulator (a subprocess) over loopback, driven through its MLI
endpoint over TCP: joint and tool-line moves done at the target, hold and resume (a new move
to the same target), stop, protective stop -> reportFault, refused operations."""

from __future__ import annotations

import asyncio
import signal
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import pytest_asyncio

from cospace.protocol.convert import X_to_carpos
from tests.adapters.conftest import Peer
from tests.adapters.ur_rig import SPEED, Emulator, needs_ur_rtde, start_emulator

pytestmark = [needs_ur_rtde, pytest.mark.asyncio]

Msg = dict[str, Any]


class UrRig:
    def __init__(self, emulator: Emulator, adapter: Any) -> None:
        self.emulator, self.adapter = emulator, adapter
        self.cell = emulator.cell


async def make_rig(tmp: Path, *extra: str, watchdog_hz: float | None = None) -> UrRig:
    from cospace.adapters.ur.endpoint import UrEndpoint

    emu = await start_emulator(tmp, *extra, watchdog_hz=watchdog_hz)
    try:
        adapter = UrEndpoint(emu.cell, "arm1", speed=SPEED, port=0)
        await adapter.start()
    except BaseException:
        emu.kill()
        raise
    return UrRig(emu, adapter)


async def make_rig_without_watchdog(tmp: Path) -> UrRig:
    """A rig on a cell whose arms have no ``watchdog_register``."""
    from cospace.adapters.ur.endpoint import UrEndpoint

    emu = await start_emulator(tmp, strip_watchdog=True)
    try:
        adapter = UrEndpoint(emu.cell, "arm1", speed=SPEED, port=0)
        await adapter.start()
    except BaseException:
        emu.kill()
        raise
    return UrRig(emu, adapter)


@pytest_asyncio.fixture
async def rig(tmp_path: Path) -> AsyncIterator[UrRig]:
    r = await make_rig(tmp_path)
    try:
        yield r
    finally:
        await Peer.abort_all()
        await r.adapter.stop()
        r.emulator.kill()


def ended(msg: Msg) -> bool:
    return msg.get("op") in ("reportDone", "reportFailed")


def home(rig: UrRig) -> np.ndarray:
    q = rig.cell.arm("arm1").home_q
    assert q is not None
    return q


def feedback(peer: Peer) -> list[Msg]:
    return [msg for msg in peer.seen if msg.get("op") == "reportFeedback"]


async def test_a_joint_move_is_movej_done_at_the_target(rig: UrRig) -> None:
    peer = await Peer.connect(rig.adapter.port)
    target = home(rig).copy()
    target[0] -= 0.3
    reply = await peer.request("movePTPJointAbs", jointPoints=[float(v) for v in target])
    assert reply["rc"] == 0, reply
    done = await peer.until(ended)
    assert done["op"] == "reportDone" and done["cmd"] == reply["re"], done
    fb = feedback(peer)
    assert fb[-1]["seq"] == done["feedbackSeq"]
    assert fb[-1]["pos"] == pytest.approx(list(target), abs=1e-3)
    seqs = [msg["seq"] for msg in fb]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    # a joint-space line: every joint's share of the way is the same at every report
    qs = np.array([msg["pos"] for msg in fb])
    q0 = qs[0]
    assert np.allclose(qs[:, 1:], q0[1:], atol=1e-6)
    await peer.close()
    await rig.adapter.stop()
    summary = rig.emulator.finish()
    assert summary["arms"]["arm1"]["motions"] == 1
    assert summary["arms"]["arm1"]["q_deg"] == pytest.approx(list(np.degrees(target)), abs=0.06)


async def test_a_cartesian_move_on_a_linear_arm_is_movel(rig: UrRig) -> None:
    from cospace.robots.fk import ToolFk

    peer = await Peer.connect(rig.adapter.port)
    arm = rig.cell.arm("arm1")
    fk = ToolFk(arm.model)
    X0 = arm.X_WB @ fk.X_BT(home(rig))
    X1 = X0.copy()
    X1[:3, 3] += [0.06, -0.05, -0.04]
    reply = await peer.request("movePTPCartesianAbs", carPoint=X_to_carpos(X1).model_dump())
    assert reply["rc"] == 0, reply
    done = await peer.until(ended, timeout=20.0)
    assert done["op"] == "reportDone", done
    tool = [(arm.X_WB @ fk.X_BT(np.asarray(msg["pos"])))[:3, 3] for msg in feedback(peer)]
    u = (X1[:3, 3] - X0[:3, 3]) / np.linalg.norm(X1[:3, 3] - X0[:3, 3])
    off_line = [np.linalg.norm(np.cross(p - X0[:3, 3], u)) for p in tool]
    assert max(off_line) < 1e-3  # a tool line
    assert np.linalg.norm(tool[-1] - X1[:3, 3]) < 0.5e-3
    await peer.close()


async def test_pause_is_stopl_resume_is_a_new_move_to_the_same_target(rig: UrRig) -> None:
    from cospace.robots.fk import ToolFk

    peer = await Peer.connect(rig.adapter.port)
    arm = rig.cell.arm("arm1")
    fk = ToolFk(arm.model)
    X0 = arm.X_WB @ fk.X_BT(home(rig))
    X1 = X0.copy()
    X1[:3, 3] += [0.15, 0.0, 0.0]  # 150 mm at 100 mm/s: about 2.5 s of sim time
    reply = await peer.request("movePTPCartesianAbs", carPoint=X_to_carpos(X1).model_dump())
    assert reply["rc"] == 0, reply
    await asyncio.sleep(1.2 / SPEED)  # at full speed
    assert (await peer.request("pause"))["rc"] == 0
    await asyncio.sleep(1.8 / SPEED)  # stopl at 100 mm/s^2 from 100 mm/s: 1 s, 50 mm
    await peer.request("getState")  # reads every report so far
    n = len(feedback(peer))
    await asyncio.sleep(0.5 / SPEED)
    await peer.request("getState")
    held = feedback(peer)[n:]
    assert held, "feedback goes on while held"
    q_held = np.array([msg["pos"] for msg in held])
    assert np.ptp(q_held, axis=0).max() < 1e-4  # at rest, held
    assert not any(ended(msg) for msg in peer.seen)
    p_held = (arm.X_WB @ fk.X_BT(q_held[-1]))[:3, 3]
    travelled = np.linalg.norm(p_held - X0[:3, 3])
    assert 0.02 < travelled < 0.145  # stopped short of the target
    assert (await peer.request("resume"))["rc"] == 0
    done = await peer.until(ended, timeout=20.0)
    assert done["op"] == "reportDone", done
    tool = [(arm.X_WB @ fk.X_BT(np.asarray(msg["pos"])))[:3, 3] for msg in feedback(peer)]
    u = (X1[:3, 3] - X0[:3, 3]) / np.linalg.norm(X1[:3, 3] - X0[:3, 3])
    assert max(np.linalg.norm(np.cross(p - X0[:3, 3], u)) for p in tool) < 1e-3  # one line
    assert np.linalg.norm(tool[-1] - X1[:3, 3]) < 0.5e-3
    assert rig.adapter.runner.holds_sent == 1
    await peer.close()
    await rig.adapter.stop()
    summary = rig.emulator.finish()
    # the move, the stop program and the resumed move
    assert summary["arms"]["arm1"]["programs"] == 3
    assert summary["arms"]["arm1"]["motions"] == 2


async def test_stop_ends_the_move_failed_at_rest_and_drops_the_queue(rig: UrRig) -> None:
    peer = await Peer.connect(rig.adapter.port)
    target = home(rig).copy()
    target[0] -= 0.8
    first = await peer.request("movePTPJointAbs", jointPoints=[float(v) for v in target])
    queued = await peer.request("movePTPJointAbs", jointPoints=[float(v) for v in home(rig)])
    await asyncio.sleep(1.0 / SPEED)
    assert (await peer.request("stop"))["rc"] == 0
    a = await peer.until(ended)
    b = await peer.until(ended)
    by_cmd = {a["cmd"]: a, b["cmd"]: b}
    assert by_cmd[queued["re"]]["op"] == "reportFailed"
    assert by_cmd[first["re"]]["op"] == "reportFailed"
    assert by_cmd[first["re"]]["reason"] == "stopped"
    q_end = np.asarray(feedback(peer)[-1]["pos"])
    assert abs(q_end[0] - home(rig)[0]) > 0.01 and abs(q_end[0] - target[0]) > 0.01
    await peer.close()


async def test_a_protective_stop_is_a_fault_and_fails_the_move(tmp_path: Path) -> None:
    # injected by signal once the arm is moving (a sim time would race the rig's start on a
    # loaded host: the stop could come before the move is even requested)
    # the cell's 1 Hz watchdog is 250 ms of wall time at the rig's 4x: a host loaded enough to
    # hold the adapter off that long had it stop the retried move (watchdog_stops 1); this test
    # is not about the watchdog, so it gets the real cell's 1 s of wall time
    r = await make_rig(tmp_path, "--protective-stop-on-signal", "arm1", watchdog_hz=1.0 / SPEED)
    try:
        peer = await Peer.connect(r.adapter.port)
        q0 = home(r).copy()
        target = q0.copy()
        target[0] -= 0.8
        reply = await peer.request("movePTPJointAbs", jointPoints=[float(v) for v in target])
        assert reply["rc"] == 0, reply
        await peer.until(
            lambda msg: (
                msg.get("op") == "reportFeedback"
                and abs(float(msg["pos"][0]) - float(q0[0])) > 0.05
            ),
            timeout=20.0,
        )
        r.emulator.proc.send_signal(signal.SIGUSR1)
        fault = await peer.until(lambda msg: msg.get("op") == "reportFault", timeout=20.0)
        assert fault["code"] == "protective_stop" and fault["active"] is True, fault
        done = await peer.until(ended, timeout=20.0)
        assert done["op"] == "reportFailed" and "PROTECTIVE_STOP" in done["reason"], done
        state = await peer.request("getState")
        assert state["rc"] == 0
        refused = await peer.request("movePTPJointAbs", jointPoints=[float(v) for v in target])
        assert refused["code"] == "NOT_SV_ON_ERR", refused
        mark = len(peer.seen)
        assert (await peer.request("clearAlarms"))["rc"] == 0
        back = await peer.since(  # it can come before the reply (read while waiting for it)
            mark,
            lambda msg: msg.get("op") == "reportFault" and msg.get("active") is False,
            timeout=20.0,
        )
        assert back["code"] == "protective_stop"
        again = await peer.request("movePTPJointAbs", jointPoints=[float(v) for v in target])
        assert again["rc"] == 0, again
        done = await peer.until(ended, timeout=20.0)
        assert done["op"] == "reportDone", done
        await peer.close()
    finally:
        await Peer.abort_all()
        await r.adapter.stop()
        r.emulator.kill()


async def test_authorities_refused_servo_off_refuses_motions_gripper_sets_the_tool_output(
    rig: UrRig,
) -> None:
    peer = await Peer.connect(rig.adapter.port)
    q = [float(v) for v in home(rig)]
    auth = await peer.request("setMovementAuthority", cmdId="x", limit=0.5, qLimit=q, ttl=1.0)
    assert auth["code"] == "NOT_IMPLEMENTED" and "watchdog" in auth["error"]["reason"]
    assert (await peer.request("servoOFF"))["rc"] == 0
    refused = await peer.request("movePTPJointAbs", jointPoints=q)
    assert refused["code"] == "NOT_SV_ON_ERR", refused
    assert (await peer.request("servoON"))["rc"] == 0
    assert (await peer.request("getState"))["state"] & 0x01
    reply = await peer.request("closeGripper")
    assert reply["rc"] == 0, reply
    done = await peer.until(ended)
    assert done["op"] == "reportDone", done
    assert rig.adapter.last is not None and rig.adapter.last.digital_outputs & (1 << 16)
    await peer.close()


def _link_down(*, active: bool) -> Callable[[dict[str, Any]], bool]:
    def pred(msg: dict[str, Any]) -> bool:
        return (
            msg.get("op") == "reportFault"
            and msg.get("code") == "link_down"
            and msg.get("active") is active
        )

    return pred


async def test_an_rtde_link_cut_stops_the_program_at_the_controller_and_fails_the_move(
    rig: UrRig,
) -> None:
    """The feedback connection drops mid-motion: the adapter stops feeding the watchdog
    register, the controller's RTDE watchdog stops the program (the arm brakes to rest short
    of the target), and once RTDE is back the command fails: nothing moves unobserved for
    longer than the watchdog's period, and the command is not lost."""
    peer = await Peer.connect(rig.adapter.port)
    target = home(rig).copy()
    target[0] -= 1.4  # about 4.3 s: the 1 s watchdog stops it well short
    reply = await peer.request("movePTPJointAbs", jointPoints=[float(v) for v in target])
    assert reply["rc"] == 0
    await asyncio.sleep(0.5 / SPEED)
    rig.adapter.rtde.rtde.disconnect()  # the RTDE connection drops mid-motion
    # (a loaded host may have shown a short link_down already, raised and cleared, before the
    # cut: the first raise after the cut is the one this test looks for)
    down = await peer.until(_link_down(active=True), timeout=20.0)
    assert down["code"] == "link_down" and down["active"] is True, down
    back = await peer.until(_link_down(active=False), timeout=20.0)
    assert back["code"] == "link_down" and back["active"] is False, back
    done = await peer.until(ended, timeout=20.0)
    assert done["op"] == "reportFailed" and done["cmd"] == reply["re"], done
    q_end = np.asarray(feedback(peer)[-1]["pos"])
    assert abs(q_end[0] - target[0]) > 0.05  # at rest short of the target
    await peer.close()
    await rig.adapter.stop()
    summary = rig.emulator.finish()
    assert summary["arms"]["arm1"]["watchdog_stops"] == 1


async def test_without_the_watchdog_an_rtde_link_cut_leaves_the_move_to_end_done(
    tmp_path: Path,
) -> None:
    """The same cut on a cell without ``watchdog_register``: the program runs on, and the
    move ends done at its target once RTDE is back (the planner held the arm as stale)."""
    r = await make_rig_without_watchdog(tmp_path)
    try:
        peer = await Peer.connect(r.adapter.port)
        target = home(r).copy()
        target[0] -= 0.8
        reply = await peer.request("movePTPJointAbs", jointPoints=[float(v) for v in target])
        assert reply["rc"] == 0
        await asyncio.sleep(0.5 / SPEED)
        r.adapter.rtde.rtde.disconnect()
        await peer.until(_link_down(active=True), timeout=20.0)
        await peer.until(_link_down(active=False), timeout=20.0)
        done = await peer.until(ended, timeout=20.0)
        assert done["op"] == "reportDone" and done["cmd"] == reply["re"], done
        assert feedback(peer)[-1]["pos"] == pytest.approx(list(target), abs=1e-3)
        await peer.close()
    finally:
        await Peer.abort_all()
        await r.adapter.stop()
        r.emulator.kill()


async def test_the_adapters_share_of_the_hold_latency(rig: UrRig) -> None:
    """From an MLI ``pause`` leaving the planner's side until the stop program is written to
    the controller's client interface (wall clock; the controller's reaction not included)."""
    import time

    sent: list[tuple[float, str]] = []
    send = rig.adapter.script.send

    async def recording(program: str) -> None:
        await send(program)
        sent.append((time.perf_counter(), program))

    rig.adapter.runner.send = recording
    peer = await Peer.connect(rig.adapter.port)
    latencies = []
    q = home(rig).copy()
    for i in range(5):
        q[0] += -0.6 if i % 2 == 0 else 0.6
        reply = await peer.request("movePTPJointAbs", jointPoints=[float(v) for v in q])
        assert reply["rc"] == 0
        await asyncio.sleep(0.6 / SPEED)
        t0 = time.perf_counter()
        await peer.request("pause")
        while not any(p.startswith("stopj") for _, p in sent):
            await asyncio.sleep(0.001)
        t_stop = next(t for t, p in sent if p.startswith("stopj"))
        latencies.append(t_stop - t0)
        sent.clear()
        await peer.request("stop")
        await peer.until(ended, timeout=20.0)
        await peer.request("resume")
    latencies.sort()
    print(
        f"adapter's hold latency share: median {latencies[2] * 1e3:.1f} ms, max "
        f"{latencies[-1] * 1e3:.1f} ms"
    )
    assert latencies[-1] < 0.1
    await peer.close()


async def test_a_second_adapter_is_refused_the_watchdog_register_in_use(rig: UrRig) -> None:
    """Only one RTDE client's input recipe may hold the heartbeat register: a second adapter
    for the same arm does not start, and the error names the field."""
    from cospace.adapters.ur.endpoint import UrEndpoint

    second = UrEndpoint(rig.cell, "arm1", speed=SPEED, port=0)
    with pytest.raises(RuntimeError, match=r"ur\.watchdog_register.*IN_USE"):
        await second.start()
    await second.stop()
    assert rig.adapter.watchdog is not None and rig.adapter.watchdog.up
