"""Every session rule of the daemon, in memory: the sans-I/O core with no socket and no loop.

The socket tests in ``tests/integration`` check the same rules end to end; these check each
rule alone and fast, with time passed by hand.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from cospace.protocol import messages as m
from cospace.protocol.codes import STATE_RECOVERING, STATE_SERVO_ON, ReturnId
from cospace.robots.cell import CellConfig
from cospace.server.core.cell_model import CellModel
from cospace.server.daemon.journal import Entry
from cospace.server.daemon.outputs import (
    Audit,
    Forward,
    JournalEnded,
    SendCommand,
    SendControl,
    SendTo,
)
from tests.server.daemon.conftest import (
    MemoryJournal,
    Rig,
    closed,
    events,
    make_rig,
    messages,
    reply_to,
)

HOME = [0.0] * 6
MOVE = {"op": "movePTPJointAbs", "jointPoints": [0.2, 0.0, 0.0, 0.0, 0.0, 0.0]}


def _config(config: CellConfig, **network: Any) -> CellConfig:
    return config.model_copy(update={"network": config.network.model_copy(update=network)})


# ------------------------------------------------------------------------------ hello


def test_a_request_before_hello_is_refused_cheaply(rig: Rig) -> None:
    s = rig.connect()
    out = rig.send(s, id=1, op="getState")
    reply = reply_to(out, s, 1)
    assert reply.rc == ReturnId.UNAUTHORIZED
    assert reply.error is not None and reply.error.field == "op"
    assert rig.core.is_open(s)


def test_too_many_lines_before_hello_close_the_connection_lingering(
    paper_config: CellConfig, paper_model: CellModel
) -> None:
    rig = make_rig(_config(paper_config, max_pre_hello_requests=3), paper_model)
    s = rig.connect()
    for i in range(3):
        rig.send(s, id=i, op="getState")
    out = rig.send(s, id=9, op="getState")
    (closing,) = events(out, s, "closing")
    assert isinstance(closing, m.ClosingEvent) and closing.code == "unauthorized"
    close = closed(out, s)
    assert close is not None and close.linger
    assert rig.core.admission.refused["pre_hello_requests"] == 1
    assert not rig.core.is_open(s)


def test_no_hello_within_the_deadline_closes_the_connection(rig: Rig) -> None:
    s = rig.connect()
    timeout = rig.core.config.network.hello_timeout_s
    assert closed(rig.tick(timeout * 0.9), s) is None
    out = rig.tick(timeout * 0.2)
    assert closed(out, s) is not None
    (closing,) = events(out, s, "closing")
    assert "hello_timeout_s" in closing.reason  # type: ignore[attr-defined]
    assert rig.core.admission.refused["hello_timeout"] == 1


def test_the_deadline_is_on_the_wall_clock_at_any_time_scale(
    paper_config: CellConfig, paper_model: CellModel
) -> None:
    rig = make_rig(paper_config, paper_model, time_scale=20.0)
    s = rig.connect()
    wall_timeout = paper_config.network.hello_timeout_s
    assert closed(rig.tick(wall_timeout * 20.0 * 0.9), s) is None  # 0.9 of it, in planner time
    assert closed(rig.tick(wall_timeout * 20.0 * 0.2), s) is not None


def test_the_oldest_stranger_makes_room_for_a_newer_one(
    paper_config: CellConfig, paper_model: CellModel
) -> None:
    rig = make_rig(_config(paper_config, max_unauthenticated=2), paper_model)
    first, second = rig.connect(), rig.connect()
    n_before = len(rig.outputs)
    third = rig.connect()
    new = rig.outputs[n_before:]
    assert closed(new, first) is not None
    assert closed(new, second) is None
    assert rig.core.is_open(third) and rig.core.is_open(second)
    assert rig.core.admission.refused["evicted"] == 1


def test_hello_twice_is_refused(rig: Rig) -> None:
    s, reply = rig.hello()
    assert reply.rc == ReturnId.OK
    again = reply_to(
        rig.send(s, id=2, op="hello", role="observer", credential="observer-demo-secret"), s, 2
    )
    assert again.rc == ReturnId.STATUS_ERR


@pytest.mark.parametrize(
    ("role", "arm", "credential", "rc", "field"),
    [
        ("application", "arm1", "wrong", ReturnId.UNAUTHORIZED, "credential"),
        ("observer", None, "wrong", ReturnId.UNAUTHORIZED, "credential"),
        ("application", "arm9", "x", ReturnId.VALUE_ERR, "arm"),
        ("controller", "arm1", "x", ReturnId.NOT_IMPLEMENTED, "role"),
    ],
)
def test_hello_refusals_name_the_field(
    rig: Rig, role: str, arm: str | None, credential: str, rc: ReturnId, field: str
) -> None:
    _, reply = rig.hello(role, arm, credential)
    assert reply.rc == rc
    assert reply.error is not None and reply.error.field == field


def test_a_missing_credential_is_told_apart_from_a_wrong_one(rig: Rig) -> None:
    s = rig.connect()
    reply = reply_to(rig.send(s, id=1, op="hello", role="application", arm="arm1"), s, 1)
    assert reply.error is not None and "no credential given" in reply.error.reason


def test_the_members_budget_refuses_an_observer_past_it(
    paper_config: CellConfig, paper_model: CellModel
) -> None:
    rig = make_rig(_config(paper_config, max_connections=1), paper_model)
    rig.hello("observer", None)
    s, reply = rig.hello("observer", None)
    assert reply.rc == ReturnId.RATE_LIMITED
    assert closed(rig.outputs, s) is not None
    assert rig.core.admission.refused["members_full"] == 1


# ------------------------------------------------------------------------- ownership


def test_one_application_owns_an_arm_until_it_leaves(rig: Rig) -> None:
    first, reply = rig.hello()
    assert reply.rc == ReturnId.OK and rig.core.owners == {"arm1": first}
    _, second = rig.hello()
    assert second.rc == ReturnId.NOT_OWNER
    rig.take(rig.core.disconnect(first, rig.t))
    assert rig.core.owners == {}
    third, reply = rig.hello()
    assert reply.rc == ReturnId.OK and rig.core.owners == {"arm1": third}


@pytest.mark.parametrize(
    "request_",
    [MOVE, {"op": "pause"}, {"op": "stop"}, {"op": "servoOFF"}, {"op": "taskBegin", "task": "t"}],
)
def test_observers_may_not_command(rig: Rig, request_: dict[str, Any]) -> None:
    s, _ = rig.hello("observer", "arm1")
    reply = reply_to(rig.send(s, id=5, **request_), s, 5)
    assert reply.rc == ReturnId.NOT_OWNER


def test_ops_the_planner_does_not_implement_are_refused_with_the_reason(rig: Rig) -> None:
    s, _ = rig.hello()
    point = {"carPos": _carpos(), "elbow": 0.0}
    move = {"op": "moveCircularCartesianAbs", "carPointR": point, "carPointT": point}
    reply = reply_to(rig.send(s, id=3, **move), s, 3)
    assert reply.rc == ReturnId.NOT_IMPLEMENTED
    assert reply.error is not None and "arc" in reply.error.reason


def test_a_session_past_its_rate_is_refused_until_its_budget_refills(
    paper_config: CellConfig, paper_model: CellModel
) -> None:
    rig = make_rig(_config(paper_config, max_requests_per_s=5.0), paper_model)
    s, _ = rig.hello("observer", "arm1")
    codes = [reply_to(rig.send(s, id=i, op="getState"), s, i).rc for i in range(10)]
    assert ReturnId.RATE_LIMITED in codes
    assert codes.count(ReturnId.OK) <= 5
    rig.t += 1.0  # one wall second later the bucket is full again
    assert reply_to(rig.send(s, id=99, op="getState"), s, 99).rc == ReturnId.OK


# -------------------------------------------------------------------------- commands


def test_a_command_needs_the_arms_controller(rig: Rig) -> None:
    s, _ = rig.hello()
    reply = reply_to(rig.send(s, id=1, **MOVE), s, 1)
    assert reply.rc == ReturnId.NOT_CONNECTED


def test_an_accepted_command_is_journalled_released_and_reported_under_the_wire_id(
    rig: Rig,
) -> None:
    rig.link_up("arm1", HOME)
    rig.link_up("arm2", HOME)
    rig.tick(0.01)
    s, _ = rig.hello()
    obs, _ = rig.hello("observer", None)
    out = rig.send(s, id="move-1", **MOVE)
    assert reply_to(out, s, "move-1").rc == ReturnId.OK
    (acc,) = [e for k, e in rig.journal.records if k == "acc"]
    assert acc.cmd == f"s{s}:move-1" and acc.wire == "move-1"
    (release,) = [o for o in out if isinstance(o, SendCommand)]
    assert release.arm == "arm1"
    assert rig.core.request_ids["arm1"] == {f"s{s}:move-1": "move-1"}
    for session in (s, obs):
        (started,) = events(out, session, "started")
        assert started.cmd == "move-1"  # type: ignore[attr-defined]
    done = rig.take(rig.core.motion_done("arm1", release.command.id, rig.t + 2.0, None))
    for session in (s, obs):
        (ev,) = events(done, session, "done")
        assert ev.cmd == "move-1"  # type: ignore[attr-defined]
    assert rig.core.request_ids["arm1"] == {}
    assert ("end", ("arm1", f"s{s}:move-1", "done")) in rig.journal.records
    # the journal's end follows the event's bytes: a crash between them reports an ended
    # command daemon_restarted, never an unreported one as ended
    (i_end,) = [i for i, o in enumerate(done) if isinstance(o, JournalEnded)]
    i_event = max(i for i, o in enumerate(done) if isinstance(o, SendTo) and o.session == s)
    assert i_event < i_end


def test_an_outstanding_id_may_not_be_reused(rig: Rig) -> None:
    rig.link_up("arm1", HOME)
    s, _ = rig.hello()
    # arm2's position is unknown, so nothing is released: both stay queued
    assert reply_to(rig.send(s, id=7, **MOVE), s, 7).rc == ReturnId.OK
    reply = reply_to(rig.send(s, id="7", **MOVE), s, "7")
    assert reply.rc == ReturnId.VALUE_ERR
    assert reply.error is not None and reply.error.field == "id"


def test_a_command_the_journal_cannot_keep_is_refused_and_never_planned(rig: Rig) -> None:
    rig.link_up("arm1", HOME)
    s, _ = rig.hello()
    rig.journal.fail = True
    reply = reply_to(rig.send(s, id=1, **MOVE), s, 1)
    assert reply.rc == ReturnId.NG
    assert reply.error is not None and "cannot journal" in reply.error.reason
    assert not rig.core.planner.arm("arm1").queue


def test_a_joint_target_outside_the_limits_names_the_joint(rig: Rig) -> None:
    rig.link_up("arm1", HOME)
    s, _ = rig.hello()
    bad = {"op": "movePTPJointAbs", "jointPoints": [0.0, 0.0, 9.0, 0.0, 0.0, 0.0]}
    reply = reply_to(rig.send(s, id=1, **bad), s, 1)
    assert reply.rc != ReturnId.OK
    assert reply.error is not None and reply.error.field == "jointPoints[2]"


def test_an_application_leaving_fails_what_it_queued_and_frees_nothing(rig: Rig) -> None:
    rig.link_up("arm1", HOME)
    s, _ = rig.hello()
    obs, _ = rig.hello("observer", None)
    rig.send(s, id=1, **MOVE)  # queued: arm2's position is unknown
    held = rig.core.planner.reservation("arm1").copy()
    out = rig.take(rig.core.disconnect(s, rig.t))
    (failed,) = events(out, obs, "failed")
    assert "disconnected" in failed.reason  # type: ignore[attr-defined]
    assert np.array_equal(rig.core.planner.reservation("arm1"), held)


def test_shutdown_refuses_commands_and_connections(rig: Rig) -> None:
    rig.link_up("arm1", HOME)
    s, _ = rig.hello()
    rig.take(rig.core.stop_accepting(rig.t))
    assert reply_to(rig.send(s, id=1, **MOVE), s, 1).rc == ReturnId.SHUTTING_DOWN
    late = rig.connect()
    (closing,) = events(rig.outputs, late, "closing")
    assert closing.code == "shutting_down"  # type: ignore[attr-defined]
    out = rig.take(rig.core.close_all(rig.t, "shutting_down", "daemon stopping"))
    assert closed(out, s) is not None


# ------------------------------------------------------------------------ forwarding


def test_owner_controls_are_forwarded_and_answered_under_the_clients_id(rig: Rig) -> None:
    rig.link_up("arm1", HOME)
    s, _ = rig.hello()
    out = rig.send(s, id="p", op="pause")
    (fwd,) = [o for o in out if isinstance(o, Forward)]
    assert fwd.arm == "arm1" and fwd.wire_id == "p" and fwd.request.id != "p"
    answer = m.Reply.ok(fwd.request.id)
    back = rig.take(rig.core.forward_reply(s, fwd.wire_id, answer, "", rig.t))
    assert reply_to(back, s, "p").rc == ReturnId.OK
    lost = rig.take(rig.core.forward_reply(s, "p", None, "timeout", rig.t))
    assert reply_to(lost, s, "p").rc == ReturnId.NOT_CONNECTED


def test_get_state_says_servo_off_once_the_controller_took_servo_off(rig: Rig) -> None:
    """The servo bit follows what the controller accepted: a refused or unanswered servoOFF
    leaves it on, an accepted one clears it, an accepted servoON sets it again."""
    rig.link_up("arm1", HOME)
    s, _ = rig.hello()

    def state(n: int) -> int:
        reply = reply_to(rig.send(s, id=f"st{n}", op="getState"), s, f"st{n}")
        assert reply.state is not None
        return reply.state & STATE_SERVO_ON

    def forward(op: str, answer_ok: bool | None) -> None:
        (fwd,) = [o for o in rig.send(s, id=op, op=op) if isinstance(o, Forward)]
        if answer_ok is None:
            rig.take(rig.core.forward_reply(s, fwd.wire_id, None, "timeout", rig.t))
            return
        answer = (
            m.Reply.ok(fwd.request.id)
            if answer_ok
            else m.Reply.fail(fwd.request.id, ReturnId.NG, "refused")
        )
        rig.take(rig.core.forward_reply(s, fwd.wire_id, answer, "", rig.t))

    assert state(0)
    forward("servoOFF", False)
    assert state(1)
    forward("servoOFF", None)
    assert state(2)
    forward("servoOFF", True)
    assert not state(3)
    forward("servoON", True)
    assert state(4)


def test_a_forward_to_a_controller_that_is_down_is_refused(rig: Rig) -> None:
    s, _ = rig.hello()
    assert reply_to(rig.send(s, id=1, op="servoON"), s, 1).rc == ReturnId.NOT_CONNECTED


def test_an_observer_of_every_arm_must_name_one_to_read_its_state(rig: Rig) -> None:
    s, _ = rig.hello("observer", None)
    reply = reply_to(rig.send(s, id=1, op="getState"), s, 1)
    assert reply.rc == ReturnId.VALUE_ERR and reply.error is not None
    assert reply.error.field == "arm"


# ------------------------------------------------------------------------- routing


def test_observers_get_the_events_of_the_arms_they_follow(rig: Rig) -> None:
    rig.link_up("arm1", HOME)
    rig.link_up("arm2", HOME)
    all_arms, _ = rig.hello("observer", None)
    only_arm2, _ = rig.hello("observer", "arm2")
    app, _ = rig.hello()
    out = rig.send(app, id=1, **MOVE)
    assert events(out, all_arms, "accepted")
    assert not events(out, only_arm2, "accepted")


def test_positions_reach_observers_at_a_reduced_rate(rig: Rig) -> None:
    rig.link_up("arm1")
    obs, _ = rig.hello("observer", "arm1")
    for seq in range(10):
        rig.take(rig.core.feedback("arm1", np.zeros(6), seq, rig.t, None))
    assert len(events(rig.outputs, obs, "position")) == 2


def test_a_controller_fault_is_relayed_to_observers_and_audited(rig: Rig) -> None:
    obs, _ = rig.hello("observer", None)
    fault = m.ReportFault(t=1.0, arm="arm1", code="collision", reason="touch")
    out = rig.take(rig.core.controller_report("arm1", fault, rig.t))
    assert [x for x in messages(out, obs) if isinstance(x, m.ReportFault)]
    assert any(isinstance(o, Audit) and o.kind == "fault" for o in out)


def test_every_verdict_is_audited(rig: Rig) -> None:
    s, _ = rig.hello()
    rig.send(s, id=1, **MOVE)
    kinds = [o.kind for o in rig.outputs if isinstance(o, Audit)]
    assert kinds[:3] == ["session_open", "ownership_taken", "hello_ok"]
    (command,) = [o for o in rig.outputs if isinstance(o, Audit) and o.kind == "command"]
    assert command.fields["code"] == "not_connected" and command.fields["id"] == 1


def test_a_line_over_the_limit_is_answered_and_ends_the_session(rig: Rig) -> None:
    s, _ = rig.hello()
    reply = m.Reply.fail(None, ReturnId.LINE_TOO_LONG, "too long")
    out = rig.take(rig.core.line_too_long(s, reply, "too long", rig.t))
    assert messages(out, s)[0] == reply
    close = closed(out, s)
    assert close is not None and close.linger


def test_a_bug_handling_a_request_answers_ng_and_the_daemon_goes_on(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    s, _ = rig.hello("observer", "arm1")

    def boom(*_: Any) -> None:
        raise RuntimeError("injected")

    monkeypatch.setattr(rig.core, "_query", boom)
    assert reply_to(rig.send(s, id=1, op="getState"), s, 1).rc == ReturnId.NG
    monkeypatch.undo()
    assert reply_to(rig.send(s, id=2, op="getState"), s, 2).rc == ReturnId.OK


# ------------------------------------------------------------------------- recovery


def test_after_an_unclean_stop_every_open_command_is_failed_to_its_application(
    paper_config: CellConfig, paper_model: CellModel
) -> None:
    open_ = [
        Entry("old-boot", "arm1", "s3:5", 5, 3, "movePTPJointAbs", 0.0, released=True),
        Entry("old-boot", "arm1", "s3:6", 6, 3, "movePTPJointAbs", 0.0),
    ]
    journal = MemoryJournal(open_, previous_clean=False)
    rig = make_rig(paper_config, paper_model, journal=journal)
    assert rig.core.status.state == "recovering"
    obs, _ = rig.hello("observer", None)
    assert events(rig.outputs, obs, "fault")  # recovering, per arm
    s, reply = rig.hello()
    assert reply.session is not None and reply.session.recovered == 2
    failed = events(rig.outputs, s, "failed")
    assert [f.cmd for f in failed] == [5, 6]  # type: ignore[attr-defined]
    assert all(f.code == "daemon_restarted" for f in failed)  # type: ignore[attr-defined]
    assert len(events(rig.outputs, obs, "failed")) == 2
    state = reply_to(rig.send(s, id="st", op="getState"), s, "st").state
    assert state is not None and state & STATE_RECOVERING and not state & STATE_SERVO_ON
    # every arm read back standing: recovery completes and the fault clears
    rig.link_up("arm1", HOME)
    rig.link_up("arm2", HOME)
    out = rig.tick(0.01)
    assert rig.core.status.state == "running"
    (cleared,) = [e for e in events(out, s, "fault") if not e.active]  # type: ignore[attr-defined]
    assert cleared.code == "recovering"  # type: ignore[attr-defined]


def _carpos() -> list[list[float]]:
    return [[1.0, 0.0, 0.0, 0.3], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.4]]


def test_a_controller_that_does_not_enforce_authorities_gets_no_guarded_release(
    rig: Rig,
) -> None:
    """What the controller's hello said reaches the planner: no ``authorities: true``, no
    release into space another arm still holds (method ``guarded``)."""
    rig.take(rig.core.link_up("arm1", rig.t))  # hello without authorities (an adapter)
    rig.take(rig.core.link_up("arm2", rig.t, authorities=True))  # the emulator's hello
    assert not rig.core.planner.arm("arm1").authorities
    assert rig.core.planner.arm("arm2").authorities


def test_task_end_for_a_task_never_begun_is_refused(rig: Rig) -> None:
    """A marker that would raise a task-finished flag for no task of this session."""
    rig.link_up("arm1", HOME)
    s, _ = rig.hello()
    reply = reply_to(rig.send(s, id=1, op="taskEnd", task="serve-1"), s, 1)
    assert reply.rc == ReturnId.STATUS_ERR
    assert reply.error is not None and reply.error.field == "task"
    assert "never begun" in reply.error.reason
    assert not rig.core.planner.arm("arm1").queue
    assert reply_to(rig.send(s, id=2, op="taskBegin", task="serve-1"), s, 2).rc == ReturnId.OK
    assert reply_to(rig.send(s, id=3, op="taskEnd", task="serve-1"), s, 3).rc == ReturnId.OK


def test_a_closing_event_to_a_session_without_an_arm_names_none(
    paper_config: CellConfig, paper_model: CellModel
) -> None:
    """Before ``hello`` the session has no arm: ``closing`` comes without one (not under the
    cell's first arm), and its line has no ``arm`` key; an application's names its arm."""
    from cospace.protocol.framing import encode

    rig = make_rig(_config(paper_config, max_pre_hello_requests=1), paper_model)
    s = rig.connect()
    rig.send(s, id=0, op="getState")
    (closing,) = events(rig.send(s, id=1, op="getState"), s, "closing")
    assert isinstance(closing, m.ClosingEvent) and closing.arm is None
    assert b'"arm"' not in encode(closing)
    app, _ = rig.hello()
    (bye,) = events(rig.take(rig.core.close_all(rig.t, "shutting_down", "stop")), app, "closing")
    assert bye.arm == "arm1"  # type: ignore[attr-defined]


def _start_q(model: CellModel) -> np.ndarray:
    from cospace.robots.frames import tool_pose_mm_deg

    kin = model.arms[0].kin
    seed = np.array([0.0, 0.3, -0.3, 0.0, -1.2, 0.0])  # the seed the core tests use
    res = kin.ik(tool_pose_mm_deg(300.0, -250.0, 330.0, 0.0, 0.0, 0.0), seed)
    assert res.q is not None
    return res.q


def test_a_straight_line_move_is_planned_where_the_arms_path_model_is_linear(rig: Rig) -> None:
    """``moveLinearCartesianRel`` on a ``linear`` arm: the planner reserves the straight tool
    line its controller moves a Cartesian target on, and releases it as such."""
    q0 = _start_q(rig.core.cell)
    rig.link_up("arm1", list(q0))
    rig.link_up("arm2", HOME)
    rig.tick(0.01)
    s, _ = rig.hello()
    down = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.03]]
    out = rig.send(s, id=7, op="moveLinearCartesianRel", carPoint={"carPos": down, "elbow": 0.0})
    assert reply_to(out, s, 7).rc == ReturnId.OK
    (release,) = [o for o in out if isinstance(o, SendCommand)]
    cmd = release.command
    X0 = rig.core.cell.arms[0].kin.fk(q0)
    expected = X0.copy()
    expected[:3, 3] += X0[:3, 2] * 0.03  # 30 mm along the tool's own z
    assert cmd.X_WT is not None and np.allclose(cmd.X_WT, expected, atol=1e-9)  # type: ignore[union-attr]
    sweep = rig.core.planner.arm("arm1").inflight_sweep
    assert sweep is not None and sweep.model == "linear"


def test_a_straight_line_move_is_refused_where_the_path_model_is_joint(
    paper_config: CellConfig,
) -> None:
    arms = list(paper_config.arms)
    arms[0] = arms[0].model_copy(update={"path_model": "joint"})
    config = paper_config.model_copy(update={"arms": arms})
    rig = make_rig(config, CellModel(config))
    rig.link_up("arm1", HOME)
    s, _ = rig.hello()
    point = {"carPos": _carpos(), "elbow": 0.0}
    reply = reply_to(rig.send(s, id=8, op="moveLinearCartesianAbs", carPoint=point), s, 8)
    assert reply.rc == ReturnId.NOT_IMPLEMENTED
    assert reply.error is not None and reply.error.field == "op"
    assert "path model is joint" in reply.error.reason
    assert not rig.core.planner.arm("arm1").queue


def test_an_arm_paused_by_an_application_that_leaves_stays_paused_with_a_clear_state(
    rig: Rig,
) -> None:
    """Pause, then disconnect: the arm is not resumed (moving it again is the next owner's
    call), its standing feedback is no freeze, observers and the next owner are told it is
    held, and the next owner's ``resume`` lets it go on."""
    rig.link_up("arm1", HOME)
    rig.link_up("arm2", HOME)
    rig.tick(0.01)
    s, _ = rig.hello()
    obs, _ = rig.hello("observer", None)
    out = rig.send(s, id="m", **MOVE)
    assert [o for o in out if isinstance(o, SendCommand)]
    out = rig.send(s, id="p", op="pause")
    assert [o.request.op for o in out if isinstance(o, Forward)] == ["pause"]  # type: ignore[attr-defined]
    assert rig.core.planner.arm("arm1").paused
    out = rig.take(rig.core.disconnect(s, rig.t))
    assert not [o for o in out if isinstance(o, Forward | SendControl)], "nothing resumes it"
    (held,) = [e for e in events(out, obs, "held") if "disconnected" in e.reason]  # type: ignore[attr-defined]
    assert held.cmd == "m"  # type: ignore[attr-defined]
    rec = rig.core.planner.arm("arm1")
    assert rec.paused and rec.inflight is not None
    for _ in range(40):  # 4 s of the same standing report: paused, not frozen
        rig.t += 0.1
        rig.feedback("arm1", HOME)
        rig.feedback("arm2", HOME)
        out = rig.tick(0.0)
        assert not [e for e in events(out, obs, "fault") if "frozen" in e.reason]  # type: ignore[attr-defined]
    new, _ = rig.hello()
    told = [e for e in events(rig.outputs, new, "held") if "disconnected" in e.reason]  # type: ignore[attr-defined]
    assert told, "the next owner is told its arm stands paused"
    out = rig.send(new, id="r", op="resume")
    assert [o.request.op for o in out if isinstance(o, Forward)] == ["resume"]  # type: ignore[attr-defined]
    assert not rig.core.planner.arm("arm1").paused
    assert events(out, obs, "resumed")


def test_a_report_that_makes_a_waiting_command_releasable_releases_it_at_once(rig: Rig) -> None:
    """The daemon core calls the planner's feedback in two parts (``feedback_update``, then
    ``release_heads``): the second still comes in the same call, so a command waiting for
    its arm's position goes out with the report that gives it, not a tick later."""
    rig.link_up("arm2", HOME)
    rig.link_up("arm1")  # no position yet
    rig.tick(0.01)
    s, _ = rig.hello()
    out = rig.send(s, id="move-1", **MOVE)
    assert reply_to(out, s, "move-1").rc == ReturnId.OK
    assert not [o for o in out if isinstance(o, SendCommand)]
    before = len(rig.outputs)
    rig.feedback("arm1", HOME)
    released = [o for o in rig.outputs[before:] if isinstance(o, SendCommand)]
    assert [o.arm for o in released] == ["arm1"]
