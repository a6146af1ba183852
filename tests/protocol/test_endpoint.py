"""The MLI controller endpoint core in memory: every session rule with no socket and no
simulator (a recording backend stands in for the controller)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

from cospace.protocol import commands as cmds
from cospace.protocol import messages as m
from cospace.protocol.codes import STATE_SERVO_ON, ReturnId
from cospace.protocol.endpoint import CloseSession, CommandEnded, EndpointCore, Send
from cospace.protocol.errors import ProtocolError
from cospace.protocol.framing import decode_controller_message, encode

NQ = 6


class RecordingBackend:
    """A controller that records what it is told and answers from fixed state."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, Any]] = []
        self.q = np.zeros(NQ)
        self.servo_on = True
        self.full: str | None = None
        self.refuse: ProtocolError | None = None
        self.explode = False
        self.queued: list[str] = []
        self.latched: list[m.Alarm] = []

    def now(self) -> float:
        return 12.5

    def reply_time(self) -> float:
        return 12.5

    def joint_position(self) -> np.ndarray:
        if self.explode:
            raise RuntimeError("boom")
        return self.q.copy()

    def tool_pose(self) -> np.ndarray:
        X = np.eye(4)
        X[:3, 3] = (0.3, 0.0, 0.4)
        return X

    def home_q(self) -> np.ndarray:
        return np.zeros(NQ)

    def joint_names(self) -> Sequence[str]:
        return [f"j{i}" for i in range(1, NQ + 1)]

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return np.full(NQ, -2.0), np.full(NQ, 2.0)

    def manip_info(self) -> m.ManipInfo:
        return m.ManipInfo(manufactur="test", type="T", axisNum=NQ, cmdCycle=10, isGripper=False)

    def base_offset(self) -> np.ndarray:
        return np.eye(4)

    def state_bits(self) -> int:
        return STATE_SERVO_ON if self.servo_on else 0

    def alarms(self) -> Sequence[m.Alarm]:
        return self.latched

    def clear_alarms(self) -> None:
        self.calls.append(("clearAlarms", None))
        self.latched.clear()

    def servo(self, on: bool) -> list[CommandEnded]:
        self.calls.append(("servo", on))
        self.servo_on = on
        return self._drop() if not on else []

    def servo_is_on(self) -> bool:
        return self.servo_on

    def queue_full(self) -> str | None:
        return self.full

    def pause(self) -> None:
        self.calls.append(("pause", None))

    def resume(self) -> None:
        self.calls.append(("resume", None))

    def stop(self) -> list[CommandEnded]:
        self.calls.append(("stop", None))
        return self._drop()

    def _drop(self) -> list[CommandEnded]:
        ended = [CommandEnded(c, 12.5, "stopped", feedback_seq=7) for c in self.queued]
        self.queued.clear()
        return ended

    def authorize(self, cmd_id: str, limit: float, q_limit: np.ndarray, expires: float) -> None:
        self.calls.append(("authorize", (cmd_id, limit, tuple(q_limit), expires)))

    def submit(self, cmd_id: str, command: cmds.ControllerCommand) -> ProtocolError | None:
        if self.refuse is not None:
            return self.refuse
        self.calls.append(("submit", (cmd_id, command)))
        self.queued.append(cmd_id)
        return None


def _line(msg: dict[str, Any]) -> bytes:
    return (json.dumps({"v": 1, **msg}) + "\n").encode()


def _messages(outputs: Sequence[object], session: int) -> list[m.Message]:
    out: list[m.Message] = []
    for o in outputs:
        if isinstance(o, Send) and o.session == session:
            for raw in o.data.splitlines():
                msg = decode_controller_message(raw)
                assert not isinstance(msg, ProtocolError), msg
                out.append(msg)
    return out


def _reply(outputs: Sequence[object], session: int) -> m.Reply:
    replies = [x for x in _messages(outputs, session) if isinstance(x, m.Reply)]
    assert len(replies) == 1, replies
    return replies[0]


@pytest.fixture
def backend() -> RecordingBackend:
    return RecordingBackend()


@pytest.fixture
def core(backend: RecordingBackend) -> EndpointCore:
    return EndpointCore("arm1", backend, server_name="test/1", arms=("arm1", "arm2"))


def _hello(core: EndpointCore, role: str = "application", **extra: Any) -> tuple[int, m.Reply]:
    s = core.connect("peer")
    args = {"arm": "arm1", **extra} if role != "observer" else extra
    out = core.receive_data(s, _line({"id": 1, "op": "hello", "role": role, **args}))
    return s, _reply(out, s)


def test_hello_must_come_first(core: EndpointCore) -> None:
    s = core.connect("peer")
    reply = _reply(core.receive_data(s, _line({"id": 1, "op": "getState"})), s)
    assert reply.rc == ReturnId.UNAUTHORIZED


def test_hello_opens_an_application_session_with_the_cells_arms(core: EndpointCore) -> None:
    s, reply = _hello(core)
    assert reply.rc == ReturnId.OK
    assert reply.session is not None
    assert reply.session.server == "test/1"
    assert reply.session.arms == ("arm1", "arm2")
    assert reply.session.authorities is False  # unless the backend enforces them
    assert core.owner == s
    again = _reply(core.receive_data(s, _line({"id": 2, "op": "hello", "role": "observer"})), s)
    assert again.rc == ReturnId.STATUS_ERR


@pytest.mark.parametrize(
    ("extra", "field"), [({"role": "controller", "arm": "arm1"}, "role"), ({"arm": "arm2"}, "arm")]
)
def test_hello_refusals_name_the_field(
    core: EndpointCore, extra: dict[str, Any], field: str
) -> None:
    s = core.connect("peer")
    msg = {"id": 1, "op": "hello", "role": "application", **extra}
    reply = _reply(core.receive_data(s, _line(msg)), s)
    assert reply.rc == ReturnId.VALUE_ERR
    assert reply.error is not None and reply.error.field == field


def test_one_owner_until_it_goes(core: EndpointCore) -> None:
    first, _ = _hello(core)
    _, second = _hello(core)
    assert second.rc == ReturnId.NOT_OWNER
    core.disconnect(first)
    third, reply = _hello(core)
    assert reply.rc == ReturnId.OK and core.owner == third


def test_a_stopping_endpoint_refuses_hello(core: EndpointCore) -> None:
    core.stopping = True
    _, reply = _hello(core)
    assert reply.rc == ReturnId.SHUTTING_DOWN


@pytest.mark.parametrize(
    "msg",
    [
        {"op": "pause"},
        {"op": "servoOFF"},
        {"op": "movePTPJointAbs", "jointPoints": [0.1] * NQ},
        {"op": "setMovementAuthority", "cmdId": "c1", "limit": 0.5, "qLimit": [0] * 6, "ttl": 1},
    ],
)
def test_observers_may_not_command(
    core: EndpointCore, backend: RecordingBackend, msg: dict[str, Any]
) -> None:
    s, _ = _hello(core, "observer")
    reply = _reply(core.receive_data(s, _line({"id": 5, **msg})), s)
    assert reply.rc == ReturnId.NOT_OWNER
    assert backend.calls == []


def test_queries_answer_from_the_backend(core: EndpointCore) -> None:
    s, _ = _hello(core, "observer")
    out = core.receive_data(
        s,
        _line({"id": 2, "op": "getFeedbackPosJoint"})
        + _line({"id": 3, "op": "getState"})
        + _line({"id": 4, "op": "getSoftLimitJoint"}),
    )
    replies = [x for x in _messages(out, s) if isinstance(x, m.Reply)]
    assert [r.re for r in replies] == [2, 3, 4]
    assert replies[1].state == STATE_SERVO_ON
    assert replies[2].softLimit is not None and len(replies[2].softLimit) == NQ


def test_a_motion_is_queued_and_its_end_goes_to_its_sender_and_observers(
    core: EndpointCore, backend: RecordingBackend
) -> None:
    app, _ = _hello(core)
    obs, _ = _hello(core, "observer")
    out = core.receive_data(
        app, _line({"id": 9, "op": "movePTPJointAbs", "jointPoints": [0.1] * 6})
    )
    assert _reply(out, app).rc == ReturnId.OK
    (call,) = [c for c in backend.calls if c[0] == "submit"]
    cmd_id, command = call[1]
    assert isinstance(command, cmds.PtpMove) and command.id == cmd_id
    assert core.pending == {cmd_id: (app, 9)}
    done = core.finished(cmd_id, 13.0, feedback_seq=41)
    for s in (app, obs):
        (report,) = _messages(done, s)
        assert isinstance(report, m.ReportDone)
        assert report.cmd == 9 and report.feedbackSeq == 41
    assert core.finished(cmd_id, 13.0) == []  # once only
    assert core.counters.commands_done == 1


def test_joint_targets_are_checked_per_joint(core: EndpointCore, backend: RecordingBackend) -> None:
    app, _ = _hello(core)
    points = [0.0, 0.0, 2.5, 0.0, 0.0, 0.0]
    out = core.receive_data(app, _line({"id": 3, "op": "movePTPJointAbs", "jointPoints": points}))
    reply = _reply(out, app)
    assert reply.rc == ReturnId.VALUE_ERR
    assert reply.error is not None and reply.error.field == "jointPoints[2]"
    short = core.receive_data(app, _line({"id": 4, "op": "movePTPJointAbs", "jointPoints": [0]}))
    assert _reply(short, app).error.field == "jointPoints"  # type: ignore[union-attr]
    assert not [c for c in backend.calls if c[0] == "submit"]


def test_servo_off_and_a_full_queue_refuse_motion(
    core: EndpointCore, backend: RecordingBackend
) -> None:
    app, _ = _hello(core)
    move = {"op": "movePTPJointAbs", "jointPoints": [0.1] * NQ}
    backend.full = "queue full (3)"
    assert _reply(core.receive_data(app, _line({"id": 1, **move})), app).rc == (
        ReturnId.FULL_MOTION_QUEUE_ERR
    )
    backend.full = None
    backend.servo_on = False
    assert _reply(core.receive_data(app, _line({"id": 2, **move})), app).rc == (
        ReturnId.NOT_SV_ON_ERR
    )


def test_a_backend_refusal_is_the_reply(core: EndpointCore, backend: RecordingBackend) -> None:
    app, _ = _hello(core)
    backend.refuse = ProtocolError(ReturnId.NOT_IMPLEMENTED, "no joint moves here", field="op")
    out = core.receive_data(app, _line({"id": 1, "op": "movePTPJointAbs", "jointPoints": [0] * 6}))
    reply = _reply(out, app)
    assert reply.rc == ReturnId.NOT_IMPLEMENTED
    assert reply.error is not None and reply.error.reason == "no joint moves here"
    assert core.pending == {}


def test_stop_reports_the_dropped_commands_right_after_its_reply(
    core: EndpointCore, backend: RecordingBackend
) -> None:
    app, _ = _hello(core)
    move = {"op": "movePTPJointAbs", "jointPoints": [0.1] * NQ}
    core.receive_data(app, _line({"id": 1, **move}) + _line({"id": 2, **move}))
    out = core.receive_data(
        app, _line({"id": 3, "op": "stop"}) + _line({"id": 4, "op": "getState"})
    )
    msgs = _messages(out, app)
    assert isinstance(msgs[0], m.Reply) and msgs[0].re == 3
    assert [type(x) for x in msgs[1:3]] == [m.ReportFailed, m.ReportFailed]
    assert [x.cmd for x in msgs[1:3]] == [1, 2]  # type: ignore[union-attr]
    assert isinstance(msgs[3], m.Reply) and msgs[3].re == 4
    assert core.pending == {}


def test_pause_resume_and_authority_reach_the_backend(
    core: EndpointCore, backend: RecordingBackend
) -> None:
    app, _ = _hello(core)
    authority = {"cmdId": "c1", "limit": 0.25, "qLimit": [0.1] * NQ, "ttl": 0.5}
    core.receive_data(
        app,
        _line({"id": 1, "op": "pause"})
        + _line({"id": 2, "op": "resume"})
        + _line({"id": 3, "op": "setMovementAuthority", **authority}),
    )
    assert backend.calls == [
        ("pause", None),
        ("resume", None),
        ("authorize", ("c1", 0.25, (0.1,) * NQ, 13.0)),  # expiry on the controller's clock
    ]


def test_an_authority_names_its_motion_by_the_request_id_the_backend_by_its_own(
    core: EndpointCore, backend: RecordingBackend
) -> None:
    """``cmdId`` is the id the motion was requested with (what the planner knows); the backend
    gets the controller command id it queued the motion under (``cospace adapter-check`` found
    the wire id passed on as it was, so the simulator never matched an authority over TCP)."""
    app, _ = _hello(core)
    move = {"op": "movePTPJointAbs", "jointPoints": [0.1] * NQ}
    core.receive_data(app, _line({"id": "arm1:app:7", **move}))
    (cid,) = core.pending
    authority = {"cmdId": "arm1:app:7", "limit": 0.25, "qLimit": [0.1] * NQ, "ttl": 0.5}
    core.receive_data(app, _line({"id": 2, "op": "setMovementAuthority", **authority}))
    assert backend.calls[-1] == ("authorize", (cid, 0.25, (0.1,) * NQ, 13.0))
    assert cid != "arm1:app:7"


def test_a_backend_bug_answers_ng_and_the_session_goes_on(
    core: EndpointCore, backend: RecordingBackend
) -> None:
    s, _ = _hello(core, "observer")
    backend.explode = True
    assert _reply(core.receive_data(s, _line({"id": 2, "op": "getFeedbackPosJoint"})), s).rc == (
        ReturnId.NG
    )
    backend.explode = False
    assert _reply(core.receive_data(s, _line({"id": 3, "op": "getState"})), s).rc == ReturnId.OK


def test_an_over_long_line_ends_the_session(backend: RecordingBackend) -> None:
    core = EndpointCore("arm1", backend, server_name="t", max_line=256)
    s, _ = _hello(core)
    out = core.receive_data(s, b'{"v":1,"id":2,"op":"getState","x":"' + b"a" * 400)
    assert isinstance(out[-1], CloseSession) and out[-1].session == s
    assert _reply(out, s).rc == ReturnId.LINE_TOO_LONG
    assert core.owner is None and core.sessions() == []


def test_a_malformed_line_is_answered_and_the_session_stays(core: EndpointCore) -> None:
    s, _ = _hello(core, "observer")
    reply = _reply(core.receive_data(s, b'{"v":1,"id":7,"op":"nope"}\n'), s)
    assert reply.rc != ReturnId.OK and reply.re == 7
    assert s in core.sessions()


def test_reports_go_to_every_listener_but_not_before_hello(core: EndpointCore) -> None:
    app, _ = _hello(core)
    obs, _ = _hello(core, "observer")
    silent = core.connect("peer")
    out = core.feedback(1.0, 100, np.zeros(NQ)) + core.fault(1.0, "collision", "touch")
    assert {o.session for o in out if isinstance(o, Send)} == {app, obs}
    assert silent not in {o.session for o in out if isinstance(o, Send)}
    (fb, fault) = _messages(out, obs)
    assert isinstance(fb, m.ReportFeedback) and fb.seq == 100
    assert isinstance(fault, m.ReportFault) and fault.arm == "arm1"


def test_an_end_for_a_closed_sender_goes_to_observers_only(
    core: EndpointCore, backend: RecordingBackend
) -> None:
    app, _ = _hello(core)
    obs, _ = _hello(core, "observer")
    core.receive_data(app, _line({"id": 1, "op": "dwell", "seconds": 0.5}))
    (cmd_id,) = backend.queued
    core.disconnect(app)
    out = core.finished(cmd_id, 2.0, reason="stopped")
    assert {o.session for o in out if isinstance(o, Send)} == {obs}
    (report,) = _messages(out, obs)
    assert isinstance(report, m.ReportFailed) and report.reason == "stopped"


def test_encode_round_trip_of_a_report_is_what_is_sent(core: EndpointCore) -> None:
    _, _ = _hello(core, "observer")
    (out,) = core.feedback(0.5, 3, np.full(NQ, 0.25))
    assert isinstance(out, Send)
    assert out.data == encode(m.ReportFeedback(t=0.5, seq=3, pos=(0.25,) * NQ))


def test_hello_says_when_the_controller_enforces_authorities(backend: RecordingBackend) -> None:
    core = EndpointCore("arm1", backend, server_name="t", authorities=True)
    _, reply = _hello(core)
    assert reply.session is not None and reply.session.authorities is True


def test_every_reply_carries_the_controllers_clock(core: EndpointCore) -> None:
    """Replies are stamped with the backend's clock (``reply_time()``, 12.5 s here), refusals too:
    the planner's round trips bound the clock offset from them."""
    s, reply = _hello(core)
    assert reply.t == 12.5
    state = _reply(core.receive_data(s, _line({"id": 2, "op": "getState"})), s)
    assert state.rc == ReturnId.OK and state.t == 12.5
    refused = _reply(core.receive_data(s, _line({"id": 3, "op": "hello", "role": "observer"})), s)
    assert refused.rc != ReturnId.OK and refused.t == 12.5
