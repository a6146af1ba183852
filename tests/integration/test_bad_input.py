"""Every kind of bad input over a real socket: a typed error reply naming the field, the session
stays usable (or is closed, for an over-long line), the daemon keeps serving everyone else and
nothing it accepted is lost."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import pytest

from cospace.clients.client import Client
from cospace.clients.scenarios.table3 import table3_program

from .conftest import Rig, is_event

pytestmark = pytest.mark.asyncio

TOOL_DOWN = "[[1,0,0,%s],[0,-1,0,%s],[0,0,-1,%s]]"

# fmt: off
BAD_LINES: list[tuple[bytes, Any, int, str, str | None]] = [
    # (line, expected re, rc, code, error.field)
    (b"hello", None, -105, "bad_request", None),
    (b"{not json", None, -105, "bad_request", None),
    (b"[1, 2]", None, -105, "bad_request", None),
    (b'"a string"', None, -105, "bad_request", None),
    (b"\xff\xfe{}", None, -105, "bad_request", None),
    (b'{"v":1,"id":1,"op":"getState","x":' + b"[" * 40 + b"]" * 40 + b"}", None, -105,
     "bad_request", None),
    (b'{"v":1,"id":2,"op":"dwell","seconds":1,"seconds":2}', None, -105, "bad_request",
     "seconds"),
    (b'{"v":1,"id":3,"op":"jump"}', 3, -105, "bad_request", "op"),
    (b'{"v":1,"id":4}', 4, -105, "bad_request", "op"),
    (b'{"id":5,"op":"getState"}', 5, -3, "VALUE_ERR", "v"),
    (b'{"v":2,"id":6,"op":"getState"}', 6, -109, "unsupported_version", "v"),
    (b'{"v":1,"id":7,"op":"dwell"}', 7, -3, "VALUE_ERR", "seconds"),
    (b'{"v":1,"id":8,"op":"dwell","seconds":"1"}', 8, -3, "VALUE_ERR", "seconds"),
    (b'{"v":1,"id":9,"op":"dwell","seconds":true}', 9, -3, "VALUE_ERR", "seconds"),
    (b'{"v":1,"id":10,"op":"dwell","seconds":-1}', 10, -3, "VALUE_ERR", "seconds"),
    (b'{"v":1,"id":11,"op":"dwell","seconds":1,"extra":2}', 11, -3, "VALUE_ERR", "extra"),
    (b'{"v":1,"id":12,"op":"movePTPCartesianAbs"}', 12, -3, "VALUE_ERR", "carPoint"),
    (b'{"v":1,"id":13,"op":"movePTPJointAbs","jointPoints":[0,NaN,0,0,0,0]}', 13, -3,
     "VALUE_ERR", "jointPoints[1]"),
    (b'{"v":1,"id":14,"op":"movePTPJointAbs","jointPoints":[0,0,Infinity,0,0,0]}', 14, -3,
     "VALUE_ERR", "jointPoints[2]"),
    (b'{"v":1,"id":15,"op":"movePTPJointAbs","jointPoints":[0,0,0,-Infinity,0,0]}', 15, -3,
     "VALUE_ERR", "jointPoints[3]"),
    (b'{"v":1,"id":16,"op":"movePTPJointAbs","jointPoints":[0,0,0,0,1e400,0]}', 16, -3,
     "VALUE_ERR", "jointPoints[4]"),
    (b'{"v":1,"id":17,"op":"movePTPJointRel","jointPoints":[0,0,0,0,0,NaN]}', 17, -3,
     "VALUE_ERR", "jointPoints[5]"),
    (b'{"v":1,"id":18,"op":"movePTPCartesianAbs","carPoint":{"carPos":'
     + (TOOL_DOWN % ("NaN", 0, 0.2)).encode() + b"}}", 18, -3, "VALUE_ERR",
     "carPoint.carPos[0][3]"),
    (b'{"v":1,"id":19,"op":"movePTPCartesianAbs","carPoint":{"carPos":'
     b"[[1,0,0,0.3],[0,1,0,0],[0,0,1.1,0.2]]}}", 19, -3, "VALUE_ERR", "carPoint.carPos"),
    (b'{"v":1,"id":20,"op":"movePTPCartesianAbs","carPoint":{"carPos":'
     b"[[1,0,0,0.3],[0,-1,0,0]]}}", 20, -3, "VALUE_ERR", "carPoint.carPos[2]"),
    (b'{"v":1,"id":21,"op":"movePTPJointAbs","jointPoints":[0,0,0,0,0]}', 21, -3, "VALUE_ERR",
     "jointPoints"),
    (b'{"v":1,"id":22,"op":"setSpeedJoint","spdRatio":150}', 22, -3, "VALUE_ERR", "spdRatio"),
    (b'{"v":1,"id":23,"op":"moveGripper","angleRatio":"50"}', 23, -3, "VALUE_ERR", "angleRatio"),
    # a pose out of reach, a joint target out of range
    (b'{"v":1,"id":24,"op":"movePTPCartesianAbs","carPoint":{"carPos":'
     + (TOOL_DOWN % (2.5, 0, 0.2)).encode() + b"}}", 24, -102, "unreachable", "carPoint"),
    (b'{"v":1,"id":25,"op":"movePTPJointAbs","jointPoints":[0,0,0,0,0,9]}', 25, -102,
     "unreachable", "jointPoints[5]"),
    # known ops the planner does not do
    (b'{"v":1,"id":26,"op":"setBaseOffset","offset":[[1,0,0,0],[0,1,0,0],[0,0,1,0]]}', 26, -6,
     "NOT_IMPLEMENTED", None),
    (b'{"v":1,"id":27,"op":"moveCircularCartesianAbs","carPointR":{"carPos":'
     + (TOOL_DOWN % (0.3, -0.25, 0.3)).encode() + b'},"carPointT":{"carPos":'
     + (TOOL_DOWN % (0.3, -0.2, 0.3)).encode() + b"}}", 27, -6, "NOT_IMPLEMENTED", None),
    (b'{"v":1,"id":28,"op":"hello","role":"application","arm":"arm1"}', 28, -2, "STATUS_ERR",
     "op"),
]
# fmt: on


async def run_table3_once(client: Client, arm: str) -> list[int]:
    ids = [await client.move_to_pose_mm_deg(*pose) for _l, pose in table3_program(arm, 1)]
    for cid in ids:
        await client.wait_done(cid, timeout=60.0)
    return ids


async def test_every_bad_input_gets_a_typed_reply_and_the_session_stays_usable(rig: Rig) -> None:
    rec = await rig.recorder()
    other = await rig.app("arm2")
    other_run = asyncio.create_task(run_table3_once(other, "arm2"))
    peer = await rig.raw_app("arm1")
    # accepted before the bad input: must still end done
    before = peer.send("dwell", seconds=0.5)
    assert (await peer.reply(before))["code"] == "OK"
    for line, re, rc, code, field in BAD_LINES:
        peer.send_raw(line + b"\n")
        reply = await peer.reply()
        error = reply.get("error") or {}
        got = (reply["re"], reply["rc"], reply["code"], error.get("field"))
        assert got == (re, rc, code, field), (line[:80], reply)
        assert error.get("reason"), reply
    # blank lines and a CR before the newline are tolerated
    peer.send_raw(b"\n   \n")
    peer.send_raw(b'{"v":1,"id":"crlf","op":"getState"}\r\n')
    assert (await peer.reply("crlf"))["code"] == "OK"
    # the session is still usable: it reads, and a good command is accepted and done
    reply = await peer.request("getFeedbackPosJoint")
    assert reply["code"] == "OK" and len(reply["pos"]) == 6
    after = peer.send(
        "movePTPCartesianAbs", carPoint={"carPos": json.loads(TOOL_DOWN % (0.35, -0.25, 0.3))}
    )
    assert (await peer.reply(after))["code"] == "OK"
    for cid in (before, after):
        await rec.wait_for(is_event("done", "arm1", cmd=cid))
    # nothing refused was queued: arm1 ran exactly the two commands it accepted
    assert {e.cmd for e in rec.of("accepted", "arm1")} == {before, after}
    assert {e.cmd for e in rec.of("done", "arm1")} == {before, after}
    # the planner's refusals are published to observers too
    assert {e.cmd for e in rec.of("rejected", "arm1")} == {21, 24, 25}
    # and the other application was served all along
    other_ids = await asyncio.wait_for(other_run, 60.0)
    assert {e.cmd for e in rec.of("done", "arm2")} == set(other_ids)
    assert not rec.of("failed")
    assert rig.sim is not None and (await rig.sim.stop())["collisions"] == 0


async def test_an_outstanding_id_is_not_reused(rig: Rig) -> None:
    """A second command under the id of one still queued is refused; the first keeps its id."""
    rec = await rig.recorder("arm1")
    peer = await rig.raw_app("arm1")
    peer.send_raw(b'{"v":1,"id":7,"op":"dwell","seconds":0.5}\n')
    assert (await peer.reply(7))["code"] == "OK"
    for same in (b"7", b'"7"'):
        peer.send_raw(b'{"v":1,"id":' + same + b',"op":"dwell","seconds":0.1}\n')
        reply = await peer.reply()
        assert (reply["code"], reply["error"]["field"]) == ("VALUE_ERR", "id"), reply
    done = await rec.wait_for(is_event("done", "arm1"))
    assert done.cmd == 7
    # once done, the id may be used again
    peer.send_raw(b'{"v":1,"id":7,"op":"dwell","seconds":0.1}\n')
    assert (await peer.reply(7))["code"] == "OK"
    await rec.wait_for(lambda e: len(rec.of("done", "arm1")) == 2)
    assert [e.cmd for e in rec.of("done", "arm1")] == [7, 7]


async def test_line_over_the_limit_closes_only_that_session(rig: Rig) -> None:
    rec = await rig.recorder()
    other = await rig.app("arm2")
    peer = await rig.raw_app("arm1")
    # The first dwell (1 s of wall time at the rig's 20x) outlasts any scheduling delay
    # before the over-long line is read, so the other two are surely unreleased when the
    # session closes (0.3 s, 15 ms of wall time, was a race on a loaded CI host).
    queued = [peer.send("dwell", seconds=s) for s in (20.0, 0.3, 0.3)]
    for cid in queued:
        assert (await peer.reply(cid))["code"] == "OK"
    await rec.wait_for(is_event("started", "arm1", cmd=queued[0]))
    limit = rig.config.network.max_line_bytes
    peer.send_raw(b'{"v":1,"id":99,"op":"dwell","seconds":1,"pad":"' + b"x" * limit + b'"}\n')
    rest = await peer.eof()
    replies = [msg for msg in rest if "re" in msg]
    assert replies and (replies[-1]["re"], replies[-1]["code"]) == (None, "line_too_long")
    assert replies[-1]["rc"] == -106
    closing = [msg for msg in rest if msg.get("event") == "closing"]
    assert closing and closing[0]["code"] == "line_too_long"
    # the one in flight completes; the unreleased ones fail with a reason
    await rec.wait_for(is_event("done", "arm1", cmd=queued[0]))
    for cid in queued[1:]:
        failed = await rec.wait_for(is_event("failed", "arm1", cmd=cid))
        assert "disconnected" in failed.reason
    # everyone else is still served, and arm1 may be owned again
    await other.wait_done(await other.dwell(0.1), timeout=10.0)
    again = await rig.app("arm1")
    await again.wait_done(await again.dwell(0.1), timeout=10.0)


async def test_line_over_the_limit_before_hello(rig: Rig) -> None:
    peer = await rig.raw()
    peer.send_raw(b"x" * (rig.config.network.max_line_bytes + 10))
    rest = await peer.eof()
    assert [msg.get("code") for msg in rest] == ["line_too_long", "line_too_long"]
    # the daemon still serves new sessions
    obs = await rig.observer("arm1")
    assert await obs.getState() & 0x01
