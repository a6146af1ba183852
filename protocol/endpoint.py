"""The MLI controller endpoint as a sans-I/O state machine: one arm's sessions, ``hello`` and
ownership, request dispatch and the reports pushed up — for any controller behind it.

A controller endpoint (docs/protocol.md §7) is what the planner daemon connects to for one arm:
the emulator (``cospace sim``) and every vendor adapter serve the same contract.  What differs is
only the controller behind it, which implements :class:`ControllerBackend`.  This module holds
everything else, with no sockets, no asyncio and no clock of its own (h11's shape):

- the shell calls :meth:`EndpointCore.connect` for a new connection and gets a session number,
  :meth:`EndpointCore.receive_data` with the bytes it read, :meth:`EndpointCore.disconnect` when
  the connection ends;
- the controller side calls :meth:`EndpointCore.feedback`, :meth:`EndpointCore.finished` and
  :meth:`EndpointCore.fault` when the controller measures, ends a command or faults;
- every call returns the :data:`EndpointOutput` list to carry out, in order: :class:`Send`
  (bytes for one session) and :class:`CloseSession`.

Rules (the same for every controller):

1. the first request of a session must be ``hello`` (``role`` ``application`` or
   ``observer``; ``controller`` is refused, this *is* the controller); the first application
   session owns the arm, a second one gets ``not_owner`` until it goes;
2. only the owner may command (motion, servo, pause / resume / stop, alarms, movement
   authorities); observers may query and get every report;
3. a motion request is converted to the in-process command (:func:`~cospace.protocol.convert.
   to_command`), joint targets are checked against the joint limits, and the backend queues it
   under a controller command id; ``OK`` means accepted; ``reportDone`` / ``reportFailed``
   (``cmd`` = the request's id) follow when the backend says it ended;
4. a line over the size limit ends the session; a malformed request is answered with its error;
   a backend exception answers ``NG`` and never ends the endpoint.

Units: m, rad, s; times on the controller's clock.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cospace.protocol import commands as cmds
from cospace.protocol import messages as m
from cospace.protocol.codes import ReturnId, code_name
from cospace.protocol.convert import X_to_carpos, X_to_hgmatrix, q_to_jointpos, to_command
from cospace.protocol.errors import LocalProtocolError, ProtocolError
from cospace.protocol.framing import LineDecoder, decode_request, encode
from cospace.protocol.limits import MAX_LINE, MAX_TEXT

FloatArray = npt.NDArray[np.float64]

log = logging.getLogger("cospace.endpoint")

OWNER_OPS = frozenset(
    {"servoON", "servoOFF", "pause", "resume", "stop", "clearAlarms", "setMovementAuthority"}
    | m.MOTION_OPS
)
"""Ops only the arm's owner (its application session) may send."""

MOTION_REQUESTS = (
    m.MovePTPJointAbs,
    m.MovePTPJointRel,
    m.MovePTPCartesianAbs,
    m.MovePTPCartesianRel,
    m.GoHome,
    m.OpenGripper,
    m.CloseGripper,
    m.MoveGripper,
    m.Dwell,
)
"""Requests that queue a command on the controller."""


class ControllerBackend(Protocol):
    """The controller behind one arm's endpoint, as the endpoint needs it.

    Queries answer from the controller's latest state; commands act at once.  A command's end
    is reported later through :meth:`EndpointCore.finished`, except the commands a ``stop`` or
    ``servoOFF`` ends at once: those are returned, and reported right after the reply.
    Raising :class:`ProtocolError` answers with its code; any other exception answers ``NG``.
    Units: rad, m, s (the controller's clock); poses are 4x4 homogeneous ``X_WT`` / ``X_WB`` in
    the workspace frame W.
    """

    def now(self) -> float:
        """The controller's time (s) — the clock of ``t`` in reports and of authority expiry."""
        ...

    def reply_time(self) -> float | None:
        """The controller's time (s) a reply is stamped with (``t``): a time between receiving
        the request and sending the reply, on the clock of the reports' ``t``, so that the
        planner's round trips bound the offset (``docs/protocol.md`` §7).  A controller whose
        clock is steady returns :meth:`now`; None for one that cannot stamp replies on the
        reports' clock (its replies carry no ``t``: no round trip, no guarded release)."""
        ...

    def joint_position(self) -> FloatArray:
        """Measured joint angles q (rad), shape (nq,)."""
        ...

    def tool_pose(self) -> FloatArray:
        """Measured tool pose ``X_WT`` (4x4, m)."""
        ...

    def home_q(self) -> FloatArray:
        """The home configuration (rad), shape (nq,)."""
        ...

    def joint_names(self) -> Sequence[str]:
        """Joint names, in q order (for error messages)."""
        ...

    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        """(q_min, q_max) in rad, shape (nq,) each; ±inf where a joint is unbounded."""
        ...

    def manip_info(self) -> m.ManipInfo:
        """``getManipInfo``'s answer."""
        ...

    def base_offset(self) -> FloatArray:
        """``X_WB`` (4x4, m): the arm's base in the workspace frame."""
        ...

    def state_bits(self) -> int:
        """``getState``'s bit set (``protocol.codes`` ``STATE_*``)."""
        ...

    def alarms(self) -> Sequence[m.Alarm]:
        """Latched alarms, oldest first."""
        ...

    def clear_alarms(self) -> None:
        """Reset the latched alarms."""
        ...

    def servo(self, on: bool) -> Sequence[CommandEnded]:
        """Servo power on or off; off stops what is running: the commands that ended so."""
        ...

    def servo_is_on(self) -> bool:
        """Whether motion may be commanded."""
        ...

    def queue_full(self) -> str | None:
        """Why one more command would not fit the controller's queue, or None."""
        ...

    def pause(self) -> None:
        """Hold the arm (it decelerates along its path per its stop behaviour)."""
        ...

    def resume(self) -> None:
        """Release a hold: the held motion carries on."""
        ...

    def stop(self) -> Sequence[CommandEnded]:
        """Hold the arm and drop the executing and queued commands: the commands so ended."""
        ...

    def authorize(self, cmd_id: str, limit: float, q_limit: FloatArray, expires: float) -> None:
        """Movement authority for controller command ``cmd_id``: not past path fraction
        ``limit`` (0..1) / configuration ``q_limit`` (rad); hold, latched, at ``expires`` (s,
        controller clock) unless renewed.  Raise :class:`ProtocolError` if not supported."""
        ...

    def submit(self, cmd_id: str, command: cmds.ControllerCommand) -> ProtocolError | None:
        """Queue ``command`` under controller id ``cmd_id``; an error refuses it."""
        ...


@dataclass(frozen=True, slots=True)
class CommandEnded:
    """Controller command ``cmd_id`` ended at ``t`` (s): done (``reason`` None) or failed
    with ``rc``; ``feedback_seq``: the last measurement before the end."""

    cmd_id: str
    t: float
    reason: str | None = None
    rc: ReturnId = ReturnId.NG
    feedback_seq: int | None = None


@dataclass(frozen=True, slots=True)
class Send:
    """Write ``data`` (one or more encoded lines) to session ``session``."""

    session: int
    data: bytes


@dataclass(frozen=True, slots=True)
class CloseSession:
    """Close session ``session`` (after writing what was sent before)."""

    session: int
    reason: str


EndpointOutput = Send | CloseSession
"""What the shell carries out, in order."""


@dataclass(eq=False, slots=True)
class _Session:
    number: int
    peer: str
    decoder: LineDecoder = field(repr=False)
    role: m.Role | None = None
    """None until ``hello``."""


@dataclass(slots=True)
class EndpointCounters:
    """What the endpoint has seen (for summaries)."""

    feedback_reports: int = 0
    commands_done: int = 0
    commands_failed: int = 0


class EndpointCore:
    """One arm's MLI controller endpoint (see the module docstring).

    - ``arm``: the arm this endpoint serves; ``arms``: every arm of the cell (``hello``'s
      ``session.arms``); ``server_name``: ``session.server`` in the ``hello`` reply;
    - ``backend``: the controller behind it;
    - ``next_command_id``: controller command ids (default ``c1``, ``c2``, ...);
    - ``who``: how replies name the controller (``"the simulator"``, ``"the adapter"``);
    - ``authorities``: whether the backend enforces movement authorities (``hello``'s reply
      says so; an endpoint that does not is never given a guarded release).
    """

    def __init__(
        self,
        arm: str,
        backend: ControllerBackend,
        *,
        server_name: str,
        arms: Sequence[str] | None = None,
        next_command_id: Callable[[], str] | None = None,
        max_line: int = MAX_LINE,
        who: str = "the controller",
        authorities: bool = False,
    ) -> None:
        self.arm = arm
        self.who = who
        self.authorities = authorities
        """Whether the backend enforces movement authorities (told in ``hello``'s reply)."""
        self.backend = backend
        self.server_name = server_name
        self.arms = tuple(arms) if arms is not None else (arm,)
        self.max_line = max_line
        if next_command_id is None:
            numbers = itertools.count(1)

            def next_command_id() -> str:
                return f"c{next(numbers)}"

        self._next_command_id = next_command_id
        self._numbers = itertools.count(1)
        self._sessions: dict[int, _Session] = {}
        self._owner: int | None = None
        self._pending: dict[str, tuple[int, m.RequestId]] = {}
        """Controller command id -> (the session that sent it, its wire request id)."""
        self.stopping = False
        """When set, ``hello`` is refused (``SHUTTING_DOWN``)."""
        self.counters = EndpointCounters()
        self._ended: list[CommandEnded] = []
        """Commands the request being answered ended (reported after its reply)."""

    # --- connections ------------------------------------------------------------------------

    @property
    def owner(self) -> int | None:
        """The owning session's number, if one has said hello as the application."""
        return self._owner

    @property
    def pending(self) -> dict[str, tuple[int, m.RequestId]]:
        """Commands accepted and not yet ended: controller id -> (session, wire id)."""
        return dict(self._pending)

    def sessions(self) -> list[int]:
        """Open sessions' numbers."""
        return list(self._sessions)

    def connect(self, peer: str) -> int:
        """A new connection from ``peer`` (for logs): its session number."""
        number = next(self._numbers)
        self._sessions[number] = _Session(number, peer, LineDecoder(self.max_line))
        log.info("%s: session %d from %s", self.arm, number, peer)
        return number

    def disconnect(self, session: int) -> None:
        """Session ``session``'s connection ended (its commands still run and end unreported
        to it; the arm is free for a new owner)."""
        if self._sessions.pop(session, None) is None:
            return
        if self._owner == session:
            self._owner = None
        log.info("%s: session %d closed", self.arm, session)

    def receive_data(self, session: int, data: bytes) -> list[EndpointOutput]:
        """Bytes read from session ``session``: replies, and a close on a fatal error."""
        s = self._sessions.get(session)
        if s is None:
            return []
        out: list[EndpointOutput] = []
        for item in s.decoder.feed(data):
            if isinstance(item, ProtocolError):  # LineTooLong: fatal
                log.warning("%s: session %d: %s", self.arm, session, item)
                out.append(Send(session, encode(item.reply())))
                out.append(CloseSession(session, str(item)))
                self.disconnect(session)
                break
            out.extend(self._line(s, item))
        return out

    # --- what the controller side reports ---------------------------------------------------

    def listeners(self) -> list[int]:
        """Sessions that get this arm's reports: every session past ``hello``."""
        return [n for n, s in self._sessions.items() if s.role is not None]

    def broadcast(self, report: m.Message) -> list[EndpointOutput]:
        """``report`` to every listener."""
        data = encode(report)
        return [Send(n, data) for n in self.listeners()]

    def feedback(self, t: float, seq: int, q: FloatArray) -> list[EndpointOutput]:
        """A measurement: q (rad) measured at ``t`` (s), numbered ``seq`` in measurement order."""
        self.counters.feedback_reports += 1
        report = m.ReportFeedback(t=float(t), seq=int(seq), pos=q_to_jointpos(q))
        return self.broadcast(report)

    def finished(
        self,
        cmd_id: str,
        t: float,
        *,
        reason: str | None = None,
        rc: ReturnId = ReturnId.NG,
        feedback_seq: int | None = None,
    ) -> list[EndpointOutput]:
        """Controller command ``cmd_id`` ended at ``t`` (s): done (``reason`` None) or failed
        with ``rc``; ``feedback_seq``: the last measurement before the end.  Reported to the
        session that sent it (if still open) and to the observers."""
        origin = self._pending.pop(cmd_id, None)
        if origin is None:
            log.debug("%s: end of unknown command %s", self.arm, cmd_id)
            return []
        session, wire_id = origin
        report: m.ReportBase
        if reason is None:
            self.counters.commands_done += 1
            report = m.ReportDone(t=float(t), cmd=wire_id, feedbackSeq=feedback_seq)
            log.info("t = %.2f s: %s done %s", t, self.arm, wire_id)
        else:
            self.counters.commands_failed += 1
            report = m.ReportFailed(
                t=float(t),
                cmd=wire_id,
                rc=rc,
                code=code_name(rc),
                reason=reason[:MAX_TEXT],
                feedbackSeq=feedback_seq,
            )
            log.info("t = %.2f s: %s failed %s: %s", t, self.arm, wire_id, reason)
        targets = [n for n, s in self._sessions.items() if s.role == "observer"]
        if session in self._sessions:
            targets.append(session)
        data = encode(report)
        return [Send(n, data) for n in targets]

    def command_ended(self, ended: CommandEnded) -> list[EndpointOutput]:
        """:meth:`finished` for a :class:`CommandEnded`."""
        return self.finished(
            ended.cmd_id,
            ended.t,
            reason=ended.reason,
            rc=ended.rc,
            feedback_seq=ended.feedback_seq,
        )

    def fault(
        self, t: float, code: str, reason: str, *, arm: str | None = None, active: bool = True
    ) -> list[EndpointOutput]:
        """A fault (``code``, for people ``reason``) about ``arm`` (default this arm), to every
        listener; ``active=False`` says it ended."""
        report = m.ReportFault(
            t=float(t), arm=arm or self.arm, code=code, reason=reason[:MAX_TEXT], active=active
        )
        return self.broadcast(report)

    # --- requests ---------------------------------------------------------------------------

    def _line(self, s: _Session, line: bytes) -> list[EndpointOutput]:
        msg = decode_request(line, self.max_line)
        if isinstance(msg, ProtocolError):
            return [Send(s.number, encode(msg.reply()))]
        try:
            reply = self._request(s, msg)
        except ProtocolError as err:  # the backend refused (e.g. an unsupported operation)
            reply = m.Reply.fail(msg.id, err.rc, err.reason, field=err.field)
        except Exception as err:  # never crash on input: a bug here answers NG
            log.exception("%s: session %d: %s failed", self.arm, s.number, msg.op)
            reply = m.Reply.fail(msg.id, ReturnId.NG, f"internal error: {type(err).__name__}")
        # stamped with the controller's clock: the planner's round trips bound the offset
        stamp = self.backend.reply_time()
        if stamp is not None:
            reply = reply.model_copy(update={"t": max(stamp, 0.0)})
        out: list[EndpointOutput] = [Send(s.number, encode(reply))]
        ended, self._ended = self._ended, []
        for e in ended:
            out.extend(self.command_ended(e))
        return out

    def _request(self, s: _Session, req: m.RequestBase) -> m.Reply:
        op = str(getattr(req, "op", ""))
        if isinstance(req, m.Hello):
            return self._hello(s, req)
        if s.role is None:
            return m.Reply.fail(req.id, ReturnId.UNAUTHORIZED, "send hello first")
        if op in OWNER_OPS and self._owner != s.number:
            return m.Reply.fail(
                req.id, ReturnId.NOT_OWNER, f"only {self.arm}'s application session may {op}"
            )
        b = self.backend
        match req:
            case m.GetFeedbackPosJoint():
                return m.Reply.ok(req.id, pos=q_to_jointpos(b.joint_position()))
            case m.GetFeedbackPosCartesian():
                return m.Reply.ok(req.id, pos=X_to_carpos(b.tool_pose()))
            case m.GetState():
                return m.Reply.ok(req.id, state=b.state_bits())
            case m.GetManipInfo():
                return m.Reply.ok(req.id, manipInfo=b.manip_info())
            case m.GetActiveAlarm():
                return m.Reply.ok(req.id, alarms=tuple(b.alarms()))
            case m.GetBaseOffset():
                return m.Reply.ok(req.id, offset=X_to_hgmatrix(b.base_offset()))
            case m.GetSoftLimitJoint():
                q_min, q_max = b.joint_limits()
                limits = tuple(
                    m.LimitValue(upper=float(hi), lower=float(lo))
                    for lo, hi in zip(q_min, q_max, strict=True)
                    if math.isfinite(lo) and math.isfinite(hi)
                )
                if len(limits) != len(q_min):
                    return m.Reply.fail(req.id, ReturnId.NOT_IMPLEMENTED, "unbounded joints")
                return m.Reply.ok(req.id, softLimit=limits)
            case m.GetHome():
                return m.Reply.ok(req.id, jointPoint=q_to_jointpos(b.home_q()))
            case m.ServoON():
                self._ended.extend(b.servo(True))
                log.info("%s: servo on", self.arm)
                return m.Reply.ok(req.id)
            case m.ServoOFF():
                self._ended.extend(b.servo(False))
                log.info("%s: servo off", self.arm)
                return m.Reply.ok(req.id)
            case m.Pause():
                b.pause()
                log.info("t = %.2f s: %s paused", b.now(), self.arm)
                return m.Reply.ok(req.id)
            case m.Resume():
                b.resume()
                log.info("t = %.2f s: %s resumed", b.now(), self.arm)
                return m.Reply.ok(req.id)
            case m.SetMovementAuthority():
                q_limit = np.array([float(v) for v in req.qLimit], dtype=np.float64)
                # cmdId is the motion's wire request id; the backend knows it by its own id
                cid = next(
                    (c for c, (_, wire) in self._pending.items() if str(wire) == req.cmdId),
                    req.cmdId,
                )
                b.authorize(cid, req.limit, q_limit, b.now() + req.ttl)
                return m.Reply.ok(req.id)
            case m.Stop():
                self._ended.extend(b.stop())
                log.info("t = %.2f s: %s stop", b.now(), self.arm)
                return m.Reply.ok(req.id)
            case m.ClearAlarms():
                b.clear_alarms()
                return m.Reply.ok(req.id)
            case _ if isinstance(req, MOTION_REQUESTS):
                return self._motion(s, req)
        return m.Reply.fail(
            req.id, ReturnId.NOT_IMPLEMENTED, f"{op} is not implemented by {self.who}"
        )

    def _hello(self, s: _Session, req: m.Hello) -> m.Reply:
        if self.stopping:
            return m.Reply.fail(req.id, ReturnId.SHUTTING_DOWN, f"{self.who} is stopping")
        if s.role is not None:
            return m.Reply.fail(req.id, ReturnId.STATUS_ERR, "the session is already open")
        if req.role == "controller":
            return m.Reply.fail(
                req.id,
                ReturnId.VALUE_ERR,
                "this is a controller endpoint: connect as application or observer",
                field="role",
            )
        if req.arm is not None and req.arm != self.arm:
            return m.Reply.fail(
                req.id, ReturnId.VALUE_ERR, f"this endpoint serves {self.arm}", field="arm"
            )
        if req.role == "application":
            if self._owner is not None:
                return m.Reply.fail(
                    req.id,
                    ReturnId.NOT_OWNER,
                    f"{self.arm} is commanded by another session",
                    field="arm",
                )
            self._owner = s.number
        s.role = req.role
        log.info("%s: session %d is %s (%s)", self.arm, s.number, req.role, req.client or "-")
        info = m.SessionInfo(
            server=self.server_name,
            role=req.role,
            arm=self.arm,
            arms=self.arms,
            maxLine=self.max_line,
            authorities=self.authorities,
        )
        return m.Reply.ok(req.id, session=info)

    def _motion(self, s: _Session, req: m.RequestBase) -> m.Reply:
        b = self.backend
        if not b.servo_is_on():
            return m.Reply.fail(req.id, ReturnId.NOT_SV_ON_ERR, "servo is off")
        full = b.queue_full()
        if full is not None:
            return m.Reply.fail(req.id, ReturnId.FULL_MOTION_QUEUE_ERR, full)
        if isinstance(req, m.MovePTPJointAbs | m.MovePTPJointRel):
            bad = self._check_joints(req)
            if bad is not None:
                return bad.reply()
        try:
            command = to_command(
                req,
                current_X_WT=b.tool_pose(),
                current_q=b.joint_position(),
                home_q=b.home_q(),
            )
        except LocalProtocolError as err:
            return m.Reply.fail(req.id, ReturnId.NOT_IMPLEMENTED, str(err))
        if isinstance(command, ProtocolError):
            return command.reply()
        if isinstance(command, cmds.TaskEnd):
            return m.Reply.fail(req.id, ReturnId.NOT_IMPLEMENTED, "tasks are the planner's")
        if isinstance(command, cmds.PtpMove) and command.q is not None:
            bad = self._check_joints(req, command.q)
            if bad is not None:
                return bad.reply()
        cid = self._next_command_id()
        refused = b.submit(cid, dataclasses.replace(command, id=cid))
        if refused is not None:
            return m.Reply.fail(req.id, refused.rc, refused.reason, field=refused.field)
        self._pending[cid] = (s.number, req.id)
        op = getattr(req, "op", "")
        log.info("t = %.2f s: %s accepted %s %s (%s)", b.now(), self.arm, op, req.id, cid)
        return m.Reply.ok(req.id)

    def _check_joints(
        self, req: m.RequestBase, q: FloatArray | None = None
    ) -> ProtocolError | None:
        """``VALUE_ERR`` naming ``jointPoints`` (or one joint of it) for a joint target that
        has the wrong length or, given ``q`` (rad), lies outside the joint limits."""
        points = getattr(req, "jointPoints", ())
        q_min, q_max = self.backend.joint_limits()
        nq = len(q_min)
        if len(points) != nq:
            return ProtocolError(
                ReturnId.VALUE_ERR,
                f"{len(points)} joint values for an arm with {nq} joints",
                field="jointPoints",
                re=req.id,
            )
        if q is None:
            return None
        for j, name in enumerate(self.backend.joint_names()):
            lo, hi = float(q_min[j]), float(q_max[j])
            if not (lo - 1e-9 <= float(q[j]) <= hi + 1e-9):
                return ProtocolError(
                    ReturnId.VALUE_ERR,
                    f"joint {name}: target {math.degrees(float(q[j])):.1f} deg is outside "
                    f"[{math.degrees(lo):.1f}, {math.degrees(hi):.1f}] deg",
                    field=f"jointPoints[{j}]",
                    re=req.id,
                )
        return None


__all__ = [
    "MOTION_REQUESTS",
    "OWNER_OPS",
    "CloseSession",
    "CommandEnded",
    "ControllerBackend",
    "EndpointCore",
    "EndpointCounters",
    "EndpointOutput",
    "Send",
]
