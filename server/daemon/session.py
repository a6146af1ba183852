"""One connection of an application or observer to the daemon.

A session must open with ``hello`` (role, arm, credential), within the budgets and deadline of
:mod:`cospace.server.daemon.admission`; before it, every other line is refused cheaply (parsed
for its id only, answered from a cached template, not audited).  An ``application`` owns its arm
(one at a time: a second one is refused with ``not_owner``) and may queue commands; an
``observer`` reads state and receives events only.  Every bad line gets a typed error reply and
the session stays usable, except an over-long line, which closes it.  Requests are rate-limited
per session (token bucket); a client that does not read its events is disconnected once its
send buffer passes a bound, so a slow client can never stall the planner.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import itertools
import json
import logging
import time
from typing import TYPE_CHECKING, Any

from cospace.protocol import messages as m
from cospace.protocol.codes import (
    CODE_BY_NAME,
    STATE_BUFFER_FULL,
    STATE_MOVING,
    STATE_RECOVERING,
    STATE_SERVO_ON,
    ReturnId,
)
from cospace.protocol.commands import Command
from cospace.protocol.convert import (
    COMMAND_OPS,
    X_to_carpos,
    planner_cmd_id,
    q_to_jointpos,
    reply_for_rejection,
    to_command,
)
from cospace.protocol.errors import LineTooLong, ProtocolError
from cospace.protocol.framing import LineDecoder, decode_request, encode, usable_request_id
from cospace.server.core.events import Accepted, Notify, Rejected
from cospace.server.core.planner import MAX_QUEUE
from cospace.server.daemon.journal import Entry, JournalError

if TYPE_CHECKING:
    from cospace.server.daemon.service import PlannerDaemon

log = logging.getLogger("cospace.session")

MAX_SEND_BUFFER = 1 << 20
"""Bytes a client may leave unread before it is disconnected (1 MiB)."""
LINGER_S = 1.0
"""Wall seconds a session closed while its client was still sending (a line over the limit,
too many requests before hello) goes on reading and dropping input, so that the reason reaches
the client instead of a reset: 1 s lets a client finish a write of a few MB on loopback."""
LINGER_BYTES = 16 << 20
"""Bytes a lingering session drops at most (16 MiB) before it closes anyway."""
MAX_LINGERING = 32
"""Sessions lingering at once, at most (beyond it they close at once): each holds an fd for up
to LINGER_S outside the budgets of :mod:`cospace.server.daemon.admission`."""
SERVER_NAME = "cospace/0.1.0"

FORWARDED_OWNER = frozenset(
    {"servoON", "servoOFF", "clearAlarms", "setSpeedCartesian", "setSpeedJoint", "pause", "resume"}
)
"""Ops forwarded to the arm's controller; only its owner may send them."""
FORWARDED_READ = frozenset(
    {
        "getActiveAlarm",
        "getMaxSpeedCartesian",
        "getMaxSpeedJoint",
        "getMinAccelTimeCartesian",
        "getMinAccelTimeJoint",
    }
)
"""Read-only ops forwarded to the controller; observers may send them."""

_serial = itertools.count(1)


class ClientSession:
    """An application or observer connection (see module docstring)."""

    def __init__(
        self, daemon: PlannerDaemon, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        self.daemon = daemon
        self.reader = reader
        self.writer = writer
        self.serial = next(_serial)
        self.role: str | None = None
        self.arm: str | None = None
        self.peer = str(writer.get_extra_info("peername"))
        net = daemon.config.network
        self._rate = net.max_requests_per_s
        self._tokens = float(net.max_requests_per_s)
        self._t_tokens = time.monotonic()
        self._closed = False
        self._linger = False
        self.pre_hello = 0
        """Lines received before hello succeeded (see ``network.max_pre_hello_requests``)."""
        self.tasks: dict[str, str] = {}
        self._relays: set[asyncio.Task[None]] = set()
        """Forwarded requests waiting for the controller's reply."""

    # ------------------------------------------------------------------ output
    def send(self, msg: m.Message) -> None:
        """Queue one message for this client."""
        self.send_bytes(encode(msg))

    def send_bytes(self, data: bytes) -> None:
        """Queue encoded bytes; disconnect a client that stopped reading.

        Never raises: it is called for every session from the controller links' and the
        planner's paths (events, positions), which one dead client must not break.
        """
        if self._closed:
            return
        transport = self.writer.transport
        if transport.is_closing():
            # the peer is gone (reset) and this session's task has not seen it yet: under uvloop
            # a write would raise RuntimeError -- in the caller, e.g. a controller link's task
            self._closed = True
            return
        if transport.get_write_buffer_size() > MAX_SEND_BUFFER:
            self.daemon.admission.throttle.warning(
                "not_reading", "session %d (%s) not reading: disconnected", self.serial, self.peer
            )
            self._closed = True
            transport.abort()
            return
        try:
            self.writer.write(data)
        except (RuntimeError, ConnectionError, OSError) as err:  # never the caller's problem
            log.info("session %d (%s) write failed: %s", self.serial, self.peer, err)
            self._closed = True
            transport.abort()

    def close_with(
        self, event_type: type[m.ClosingEvent], code: str, reason: str, *, linger: bool = False
    ) -> None:
        """Tell the client why, then close.

        ``linger`` (only from this session's own task, while the client is still sending):
        half-close and let :meth:`run` discard what the client still sends (at most
        :data:`LINGER_S`, :data:`LINGER_BYTES`) before closing, so that the kernel does not
        reset the connection over unread bytes and drop the reason before the client reads it.
        """
        if self._closed:
            return
        rc = CODE_BY_NAME[code]
        # Every event names an arm; a session without one (an observer of every arm, or one
        # that has not said hello) is told under the cell's first arm.
        arm = self.arm or self.daemon.config.arms[0].name
        try:
            self.send(event_type(arm=arm, t=self.daemon.now(), rc=rc, code=code, reason=reason))
        finally:  # the session closes even if the event cannot be sent
            self._closed = True
            admission = self.daemon.admission
            if (
                linger
                and admission.lingering < MAX_LINGERING
                and not self.writer.transport.is_closing()
                and self.writer.can_write_eof()
            ):
                self._linger = True
                admission.lingering += 1
                with contextlib.suppress(Exception):
                    self.writer.write_eof()
            else:
                self.writer.close()

    async def finish(self) -> None:
        """After the session ended (ownership given up, budgets released): if it was closed
        lingering, read and drop the client's bytes until it closes, or for at most LINGER_S /
        LINGER_BYTES; then close."""
        if not self._linger:
            return
        self._linger = False
        try:
            await self._discard_input()
        finally:
            self.daemon.admission.lingering -= 1
            self.writer.close()

    async def _discard_input(self) -> None:
        n = 0
        with contextlib.suppress(ConnectionError, OSError, TimeoutError):
            async with asyncio.timeout(LINGER_S):
                while n < LINGER_BYTES:
                    data = await self.reader.read(65536)
                    if not data:
                        break
                    n += len(data)

    # -------------------------------------------------------------------- loop
    async def run(self) -> None:
        """Read and answer requests until the client leaves."""
        decoder = LineDecoder(max_line=self.daemon.config.network.max_line_bytes)
        try:
            while not self._closed:
                data = await self.reader.read(65536)
                if not data:
                    break
                for item in decoder.feed(data):
                    if isinstance(item, LineTooLong):
                        self.send(item.reply())
                        self.close_with(m.ClosingEvent, "line_too_long", item.reason, linger=True)
                        return
                    self._line(item)
                    if self._closed:
                        return
                # one chunk (<= 64 KiB) per turn: a flooding client cannot hold the loop
                # while the controller links' feedback waits
                await asyncio.sleep(0)
        except (ConnectionError, OSError):
            pass
        finally:
            if not self._closed:
                self._closed = True
                self.writer.close()

    def _take_token(self) -> bool:
        t = time.monotonic()
        self._tokens = min(self._rate, self._tokens + (t - self._t_tokens) * self._rate)
        self._t_tokens = t
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True

    def _line(self, line: bytes) -> None:
        if self.role is None and not self._before_hello(line):
            return
        if self.role is not None and not self._take_token():
            # refused before any validation: a flood past the rate costs a JSON parse per line
            reason = "too many requests; retry later"
            self.send_bytes(quick_refusal(_peek_id(line), ReturnId.RATE_LIMITED, reason))
            return
        req = decode_request(line)
        if isinstance(req, ProtocolError):
            self.send(req.reply())
            return
        if self.role is None and not self._take_token():
            self.send(m.Reply.fail(req.id, ReturnId.RATE_LIMITED, "too many requests; retry later"))
            return
        try:
            self._handle(req)
        except Exception:  # never let one request take the daemon down
            log.exception("error handling %s from session %d", getattr(req, "op", "?"), self.serial)
            self.send(m.Reply.fail(req.id, ReturnId.NG, "internal error handling the request"))

    def _before_hello(self, line: bytes) -> bool:
        """A line before hello: True to handle it in full (a ``hello``, or a line that is not
        a JSON object, which gets its typed error); otherwise it is refused here, cheaply, and
        counted against ``network.max_pre_hello_requests`` (past it the connection closes)."""
        self.pre_hello += 1
        if self.pre_hello > self.daemon.config.network.max_pre_hello_requests:
            self.daemon.admission.too_many_requests(self)
            return False
        try:
            obj = json.loads(line)
        except (ValueError, RecursionError):
            return True
        if not isinstance(obj, dict) or obj.get("op") == "hello":
            return True
        hint = "say hello first"
        self.send_bytes(quick_refusal(obj.get("id"), ReturnId.UNAUTHORIZED, hint, "op"))
        return False

    # ----------------------------------------------------------------- audit
    def _reject(self, req: m.RequestBase, reply: m.Reply) -> None:
        """Send a refusal of a request that never reached the planner, and audit it."""
        self.send(reply)
        self._audit_reply("rejection", req, reply)

    def _hello_refused(self, req: m.Hello, reply: m.Reply) -> None:
        self.send(reply)
        self._audit_reply("hello_refused", req, reply, role=req.role, arm=req.arm)

    def _verdict(self, req: m.RequestBase, reply: m.Reply) -> None:
        """Send the verdict on a command, and audit it."""
        self.send(reply)
        self._audit_reply("command", req, reply, cmd=f"s{self.serial}:{planner_cmd_id(req.id)}")

    def _audit_reply(self, kind: str, req: m.RequestBase, reply: m.Reply, **fields: Any) -> None:
        if reply.error is not None:
            fields.setdefault("reason", reply.error.reason)
        self.daemon.audit(
            kind,
            self,
            op=str(getattr(req, "op", "")),
            id=req.id,
            rc=int(reply.rc),
            code=reply.code,
            **fields,
        )

    # --------------------------------------------------------------- requests
    def _handle(self, req: m.RequestBase) -> None:
        op = str(getattr(req, "op", ""))
        if isinstance(req, m.Hello):
            self._hello(req)
            return
        if self.role is None:
            self._reject(
                req, m.Reply.fail(req.id, ReturnId.UNAUTHORIZED, "say hello first", field="op")
            )
            return
        if op in m.PLANNER_NOT_IMPLEMENTED:
            self._reject(
                req, m.Reply.fail(req.id, ReturnId.NOT_IMPLEMENTED, _not_implemented_reason(op))
            )
            return
        owner_only = op in m.MOTION_OPS or op in FORWARDED_OWNER or op == "stop"
        if owner_only and self.role != "application":
            self._reject(
                req,
                m.Reply.fail(req.id, ReturnId.NOT_OWNER, f"{self.role} sessions may not send {op}"),
            )
            return
        if isinstance(req, m.GetStatus):
            self.send(m.Reply.ok(req.id, status=self.daemon.status.status()))
            return
        if op == "taskBegin":
            assert isinstance(req, m.TaskBegin)
            self.tasks[req.task] = "open"
            self.send(m.Reply.ok(req.id))
            return
        if op in COMMAND_OPS:
            self._command(req)
            return
        if op == "stop":
            self._stop(req)
            return
        if op in FORWARDED_OWNER or op in FORWARDED_READ:
            self._forward(req)
            return
        self._query(req)

    def _hello(self, req: m.Hello) -> None:
        d = self.daemon
        net = d.config.network
        if self.role is not None:
            self._hello_refused(
                req, m.Reply.fail(req.id, ReturnId.STATUS_ERR, "hello was already said", field="op")
            )
            return
        names = [a.name for a in d.config.arms]
        if req.role == "controller":
            self._hello_refused(
                req,
                m.Reply.fail(
                    req.id,
                    ReturnId.NOT_IMPLEMENTED,
                    "controller adapters are reached through the cell file's endpoints",
                    field="role",
                ),
            )
            return
        if req.arm is not None and req.arm not in names:
            self._hello_refused(
                req,
                m.Reply.fail(req.id, ReturnId.VALUE_ERR, f"no arm named {req.arm!r}", field="arm"),
            )
            return
        if req.role == "application":
            assert req.arm is not None
            secret = net.credentials.get(req.arm)
            if secret is not None and not _same(secret, req.credential):
                why = _credential_refusal(req.credential, f"{req.arm}'s application")
                d.admission.throttle.warning(
                    "wrong_credential",
                    "hello refused for %s from %s: %s",
                    req.arm,
                    self.peer,
                    why,
                )
                self._hello_refused(
                    req, m.Reply.fail(req.id, ReturnId.UNAUTHORIZED, why, field="credential")
                )
                return
            owner = d.owners.get(req.arm)
            if owner is not None and owner is not self:
                self._hello_refused(
                    req,
                    m.Reply.fail(
                        req.id,
                        ReturnId.NOT_OWNER,
                        f"{req.arm} is owned by another application",
                        field="arm",
                    ),
                )
                return
            # no members' budget here: one application per arm bounds them, and observers
            # (anyone with the observer credential) must not crowd an application out
            d.owners[req.arm] = self
            log.info("application %s owns %s (%s)", req.client or "?", req.arm, self.peer)
            d.audit("ownership_taken", self, role=req.role, arm=req.arm, client=req.client)
        else:
            secret = net.observer_credential
            if secret is not None and not _same(secret, req.credential):
                why = _credential_refusal(req.credential, "an observer")
                self._hello_refused(
                    req, m.Reply.fail(req.id, ReturnId.UNAUTHORIZED, why, field="credential")
                )
                return
            if self._no_room(req):
                return
        self.role = req.role
        self.arm = req.arm
        d.admission.authenticated(self)
        app_arm = req.arm if req.role == "application" else None
        recovered = d.status.to_report(app_arm)
        info = m.SessionInfo(
            server=SERVER_NAME,
            role=req.role,
            arm=req.arm,
            arms=tuple(names),
            maxLine=net.max_line_bytes,
            recovered=recovered or None,
        )
        self.send(m.Reply.ok(req.id, session=info))
        d.audit("hello_ok", self, client=req.client)
        d.status.greet(self, app_arm)

    def _no_room(self, req: m.Hello) -> bool:
        """True (the hello refused with the reason, the connection closed) when the budget of
        sessions that said hello is full."""
        why = self.daemon.admission.room_for_member()
        if why is None:
            return False
        self._hello_refused(req, m.Reply.fail(req.id, ReturnId.RATE_LIMITED, why))
        self.daemon.admission.member_refused(self, why)
        return True

    def _command(self, req: m.RequestBase) -> None:
        d = self.daemon
        assert self.arm is not None
        arm = self.arm
        if not d.accepting:
            self._verdict(
                req, m.Reply.fail(req.id, ReturnId.SHUTTING_DOWN, "the planner daemon is stopping")
            )
            return
        link = d.links[arm]
        if not link.connected:
            self._verdict(
                req,
                m.Reply.fail(
                    req.id, ReturnId.NOT_CONNECTED, f"controller of {arm} is not connected"
                ),
            )
            return
        rec = d.planner.arm(arm)
        arm_model = d.cell.arms[d.cell.arm_index(arm)]
        kin = arm_model.kin
        q_ref = rec.last_q_target if rec.last_q_target is not None else rec.q
        if q_ref is None and isinstance(req, m.MovePTPCartesianRel | m.MovePTPJointRel):
            # a relative move needs the position it is relative to
            self._verdict(
                req,
                m.Reply.fail(req.id, ReturnId.NOT_CONNECTED, f"position of {arm} is not known yet"),
            )
            return
        made = to_command(
            req,
            current_X_WT=None if q_ref is None else kin.fk(q_ref),
            current_q=q_ref,
            home_q=arm_model.home_q,
        )
        if isinstance(made, ProtocolError):
            self._verdict(req, made.reply())
            return
        cmd = _renamed(made, f"s{self.serial}:{planner_cmd_id(req.id)}")
        if any(c.id == cmd.id for c, _t in rec.queue):
            # Refused here, not by the planner: its rejection would be published under this
            # id and drop the wire id of the command still outstanding under it (and 5 and "5"
            # are the same planner id).
            self._verdict(
                req,
                m.Reply.fail(
                    req.id,
                    ReturnId.VALUE_ERR,
                    f"id {req.id!r} names a command still outstanding; use a new id",
                    field="id",
                ),
            )
            return
        entry = Entry(d.journal.boot, arm, cmd.id, req.id, self.serial, op_of(req), time.time())
        try:  # on disk (fsync'd) before the verdict: a crash after OK cannot lose it
            d.journal.accepted(entry)
        except JournalError as err:
            log.error("command %s of %s refused: %s", cmd.id, arm, err)
            self._verdict(req, m.Reply.fail(req.id, ReturnId.NG, f"cannot journal it: {err}"))
            return
        d.request_ids[arm][cmd.id] = req.id
        actions = d.planner.submit(arm, cmd, d.now())
        verdict: m.Reply = m.Reply.ok(req.id)
        for a in actions:
            if isinstance(a, Notify) and isinstance(a.event, Rejected) and a.event.cmd_id == cmd.id:
                verdict = reply_for_rejection(req.id, a.event.code, a.event.reason)
                if a.event.code == "queue_full":
                    verdict = m.Reply.fail(req.id, ReturnId.FULL_MOTION_QUEUE_ERR, a.event.reason)
                elif a.event.code in ("unreachable", "out_of_workspace", "bad_command"):
                    target = _target_field(req, made, kin)
                    if target is not None and verdict.error is not None:
                        verdict = m.Reply.fail(
                            req.id, verdict.rc, verdict.error.reason, field=target
                        )
            elif (
                isinstance(a, Notify) and isinstance(a.event, Accepted) and a.event.cmd_id == cmd.id
            ):
                log.info("accepted %s on %s (%s)", cmd.id, arm, type(cmd).__name__)
        self._verdict(req, verdict)
        d.apply(actions)

    def _stop(self, req: m.RequestBase) -> None:
        d = self.daemon
        assert self.arm is not None
        d.apply(d.planner.cancel_queued(self.arm, d.now(), "stopped by the application"))
        self._forward(req)

    def _forward(self, req: m.RequestBase) -> None:
        d = self.daemon
        arm = self.arm
        if arm is None:
            self.send(
                m.Reply.fail(
                    req.id, ReturnId.VALUE_ERR, "name an arm in hello to use this", field="arm"
                )
            )
            return
        link = d.links[arm]
        if not link.connected:
            self.send(
                m.Reply.fail(
                    req.id, ReturnId.NOT_CONNECTED, f"controller of {arm} is not connected"
                )
            )
            return
        wire_id = req.id
        fwd = req.model_copy(update={"id": f"fwd-{self.serial}-{wire_id}"})

        async def relay() -> None:
            try:
                reply = await link.request(fwd)
            except (TimeoutError, ConnectionError) as err:
                self.send(
                    m.Reply.fail(wire_id, ReturnId.NOT_CONNECTED, f"controller: {err or 'timeout'}")
                )
                return
            self.send(reply.model_copy(update={"re": wire_id}))

        # keep a reference: the loop holds tasks only weakly, a collected one never replies
        task = asyncio.get_running_loop().create_task(relay(), name=f"relay-{self.serial}")
        self._relays.add(task)
        task.add_done_callback(self._relays.discard)

    def _query(self, req: m.RequestBase) -> None:
        d = self.daemon
        arm = self.arm
        if arm is None:
            self.send(
                m.Reply.fail(
                    req.id, ReturnId.VALUE_ERR, "name an arm in hello to use this", field="arm"
                )
            )
            return
        a = d.cell.arms[d.cell.arm_index(arm)]
        cfg = d.config.arm(arm)
        rec = d.planner.arm(arm)
        q = d.links[arm].q_latest
        if isinstance(req, m.GetFeedbackPosJoint | m.GetFeedbackPosCartesian):
            if q is None:
                self.send(
                    m.Reply.fail(req.id, ReturnId.NOT_CONNECTED, f"no feedback from {arm} yet")
                )
                return
            if isinstance(req, m.GetFeedbackPosJoint):
                self.send(m.Reply.ok(req.id, pos=q_to_jointpos(q)))
            else:
                self.send(m.Reply.ok(req.id, pos=X_to_carpos(a.kin.fk(q))))
            return
        if isinstance(req, m.GetState):
            state = STATE_SERVO_ON if d.links[arm].connected else 0
            if rec.state == "BUSY":
                state |= STATE_MOVING
            if len(rec.queue) >= MAX_QUEUE:
                state |= STATE_BUFFER_FULL
            if d.status.holding:
                state |= STATE_RECOVERING
            self.send(m.Reply.ok(req.id, state=state))
            return
        if isinstance(req, m.GetManipInfo):
            info = m.ManipInfo(
                manufactur="cospace",
                type=cfg.model,
                axisNum=a.kin.nq,
                cmdCycle=max(1, round(d.config.timing.sampling_period_s * 1000)),
                isGripper=True,
            )
            self.send(m.Reply.ok(req.id, manipInfo=info))
            return
        if isinstance(req, m.GetSoftLimitJoint):
            limits = tuple(
                m.LimitValue(upper=float(u), lower=float(lo))
                for lo, u in zip(a.kin.q_lower, a.kin.q_upper, strict=True)
            )
            self.send(m.Reply.ok(req.id, softLimit=limits))
            return
        if isinstance(req, m.GetSoftLimitCartesian):
            # the arm's own limits: the box of its tool's reach (targets outside are refused)
            lo, hi = d.cell.reach_box(a.index)
            lim = [m.LimitValue(upper=float(hi[i]), lower=float(lo[i])) for i in range(3)]
            self.send(m.Reply.ok(req.id, xLimit=lim[0], yLimit=lim[1], zLimit=lim[2]))
            return
        if isinstance(req, m.GetBaseOffset):
            X = cfg.X_WB
            self.send(
                m.Reply.ok(req.id, offset=tuple(tuple(float(v) for v in row) for row in X[:3]))
            )
            return
        if isinstance(req, m.GetHome):
            self.send(m.Reply.ok(req.id, jointPoint=q_to_jointpos(a.home_q)))
            return
        self.send(
            m.Reply.fail(
                req.id, ReturnId.NOT_IMPLEMENTED, f"{getattr(req, 'op', '?')} is not supported"
            )
        )


_TEMPLATES: dict[tuple[ReturnId, str, str | None], tuple[bytes, bytes]] = {}


def quick_refusal(wire_id: object, rc: ReturnId, reason: str, field: str | None = None) -> bytes:
    """The encoded error reply (``rc``, ``reason``, ``field``) to the request with id
    ``wire_id`` (as it came off the wire; ``re: null`` unless it is a usable id), the same bytes
    :func:`~cospace.protocol.framing.encode` gives, from a template cached per refusal."""
    key = (rc, reason, field)
    parts = _TEMPLATES.get(key)
    if parts is None:
        head, _, tail = encode(m.Reply.fail(0, rc, reason, field=field)).partition(b'"re":0,')
        parts = _TEMPLATES[key] = (head + b'"re":', b"," + tail)
    return parts[0] + json.dumps(usable_request_id(wire_id)).encode() + parts[1]


def _peek_id(line: bytes) -> object:
    """The ``id`` of a line, if it is a JSON object (no validation), else None."""
    try:
        obj = json.loads(line)
    except (ValueError, RecursionError):
        return None
    return obj.get("id") if isinstance(obj, dict) else None


def op_of(req: m.RequestBase) -> str:
    """The ``op`` of a request (as journalled)."""
    return str(getattr(req, "op", "?"))


def _target_field(req: m.RequestBase, cmd: Command, kin: Any) -> str | None:
    """The argument a refused command's target came from: ``carPoint``, ``jointPoints`` (wrong
    length) or ``jointPoints[j]`` (the first joint outside its limits)."""
    if isinstance(req, m.MovePTPCartesianAbs | m.MovePTPCartesianRel):
        return "carPoint"
    if not isinstance(req, m.MovePTPJointAbs | m.MovePTPJointRel):
        return None
    q = getattr(cmd, "q", None)
    if q is None or len(q) != kin.nq or len(req.jointPoints) != kin.nq:
        return "jointPoints"
    for j in range(kin.nq):
        if not kin.q_lower[j] <= q[j] <= kin.q_upper[j]:
            return f"jointPoints[{j}]"
    return "jointPoints"


_PATH_OPS = frozenset(
    {
        "moveLinearCartesianAbs",
        "moveLinearCartesianRel",
        "moveCircularCartesianAbs",
        "moveCircularCartesianRel",
    }
)
_MODEL_OPS = frozenset(
    {"setBaseOffset", "setControlPointOffset", "setSoftLimitCartesian", "setSoftLimitJoint"}
)


def _not_implemented_reason(op: str) -> str:
    """Why the planner refuses ``op`` (one of ``PLANNER_NOT_IMPLEMENTED``; docs/protocol.md §8)."""
    if op in _PATH_OPS:
        why = "its path models, and so its reservations, are PTP only"
    elif op in _MODEL_OPS:
        why = "it would change the cell model the planner was built from"
    elif op == "setHome":
        why = "home is in the cell file"
    elif op == "setMovementAuthority":
        why = "it is a controller operation, which the planner itself sends to controllers"
    else:
        why = "it would change the motion the planner predicts"
    return f"{op} is not supported by the planner: {why}"


def _credential_refusal(given: str | None, who: str) -> str:
    """Why a ``hello`` is refused for its credential: none was given, or it is wrong."""
    if given is None:
        return f"no credential given: {who} needs the cell's credential"
    return "wrong credential"


def _same(secret: str, given: str | None) -> bool:
    return given is not None and hmac.compare_digest(secret.encode(), given.encode())


def _renamed(cmd: Command, new_id: str) -> Command:
    import dataclasses

    return dataclasses.replace(cmd, id=new_id)
