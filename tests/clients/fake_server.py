"""A small fake planner daemon for client tests: real TCP on 127.0.0.1, the real wire format.

It speaks the application side of the MLI with ``cospace.protocol.framing`` (decode requests, encode
replies and events) and emulates just enough of the planner: ``hello`` with credentials,
queued commands per arm executed one after another (``accepted``, ``started``, ``done``
events, a few ms each), ``taskDone`` when a ``taskEnd`` reaches the head of the queue, events
copied to observers, and some canned answers to queries.  Hooks let a test make it refuse,
fail, hang up or send garbage.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field

from cospace.protocol import messages as m
from cospace.protocol.codes import ReturnId
from cospace.protocol.errors import ProtocolError
from cospace.protocol.framing import LineDecoder, decode_request, encode

HOME_Q = (0.0, 0.3, -0.3, 0.0, -1.2, 0.0)
TOOL_POSE = m.CarPosWithElbow(
    carPos=((1.0, 0.0, 0.0, 0.3), (0.0, -1.0, 0.0, -0.25), (0.0, 0.0, -1.0, 0.2))
)
FAIL_DWELL_S = 13.0
"""A ``dwell`` of this many seconds is accepted, started, then fails (``failed`` event)."""


@dataclass
class Session:
    """One connection to the fake server."""

    writer: asyncio.StreamWriter
    role: str | None = None
    arm: str | None = None
    requests: list[m.RequestBase] = field(default_factory=list)

    def send(self, msg: m.Message) -> None:
        if not self.writer.is_closing():
            self.writer.write(encode(msg))


@dataclass
class _Job:
    session: Session
    request: m.RequestBase


class FakeServer:
    """The fake daemon; ``await start()`` then connect to :attr:`port`."""

    def __init__(
        self,
        *,
        arms: tuple[str, ...] = ("arm1", "arm2"),
        credentials: dict[str, str] | None = None,
        observer_credential: str | None = None,
        motion_s: float = 0.002,
    ) -> None:
        self.arms = arms
        self.credentials = credentials or {}
        self.observer_credential = observer_credential
        self.motion_s = motion_s
        self.sessions: list[Session] = []
        self.owners: dict[str, Session] = {}
        self.queues: dict[str, asyncio.Queue[_Job]] = {}
        self.workers: list[asyncio.Task[None]] = []
        self.handlers: set[asyncio.Task[None]] = set()
        self.t = 0.0
        self.port = 0
        self.log: list[str] = []
        """``"ARM OP [TASK]"`` per request and ``"ARM taskDone TASK"`` per flag, in order."""
        self.server: asyncio.Server | None = None
        # hooks
        self.after_hello: list[bytes] = []
        """Raw lines sent right after each ``hello`` reply (garbage tests)."""
        self.hang_up_on: str | None = None
        """Close the connection, without replying, on the first request of this op."""
        self.silent_ops: set[str] = set()
        """Ops accepted but never run (no events): their commands stay pending."""
        self.refuse: Callable[[m.RequestBase], m.Reply | None] | None = None
        """Extra refusal rule: a reply to send instead of OK."""
        self.recovered: list[m.FailedEvent] = []
        """Announced in an application's ``session.recovered`` and sent after its reply (as
        the daemon does after a restart)."""
        self.late_recovered: list[m.FailedEvent] = []
        """Sent unannounced just before the reply to the next command (a race test)."""

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._on_client, "127.0.0.1", 0)
        self.port = int(self.server.sockets[0].getsockname()[1])
        for arm in self.arms:
            self.queues[arm] = asyncio.Queue()
            self.workers.append(asyncio.get_running_loop().create_task(self._worker(arm)))
        return self.port

    async def close(self) -> None:
        for task in (*self.workers, *self.handlers):
            task.cancel()
        for task in (*self.workers, *self.handlers):
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for s in self.sessions:
            s.writer.close()
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()

    def requests(self, arm: str, role: str = "application") -> list[m.RequestBase]:
        """Every request the application sessions of ``arm`` sent, in order."""
        return [r for s in self.sessions if s.arm == arm and s.role == role for r in s.requests]

    # ------------------------------------------------------------------ events

    def _now(self) -> float:
        self.t += 0.01
        return round(self.t, 3)

    def publish(self, ev: m.EventBase) -> None:
        """Send ``ev`` to its arm's application and to the observers following it."""
        for s in self.sessions:
            if (s.role == "application" and s.arm == ev.arm) or (
                s.role == "observer" and s.arm in (None, ev.arm)
            ):
                s.send(ev)

    async def _worker(self, arm: str) -> None:
        queue = self.queues[arm]
        while True:
            job = await queue.get()
            req = job.request
            if isinstance(req, m.TaskEnd):
                self.log.append(f"{arm} taskDone {req.task}")
                self.publish(m.TaskDoneEvent(arm=arm, t=self._now(), task=req.task))
                continue
            self.publish(
                m.StartedEvent(arm=arm, t=self._now(), cmd=req.id, controllerCmd=f"c{req.id}")
            )
            self.publish(m.ArmStateEvent(arm=arm, t=self._now(), state="BUSY"))
            await asyncio.sleep(self.motion_s)
            if isinstance(req, m.Dwell) and req.seconds == FAIL_DWELL_S:
                self.publish(
                    m.FailedEvent(
                        arm=arm,
                        t=self._now(),
                        cmd=req.id,
                        rc=ReturnId.NG,
                        code="NG",
                        reason="controller fault",
                    )
                )
            else:
                self.publish(m.DoneEvent(arm=arm, t=self._now(), cmd=req.id))
            if queue.empty():
                self.publish(m.ArmStateEvent(arm=arm, t=self._now(), state="IDLE"))

    # ------------------------------------------------------------------ sessions

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self.handlers.add(task)
        session = Session(writer)
        self.sessions.append(session)
        decoder = LineDecoder()
        try:
            while True:
                data = await reader.read(65536)
                if not data:
                    break
                for line in decoder.feed(data):
                    if isinstance(line, ProtocolError):
                        session.send(line.reply())
                        return
                    msg = decode_request(line)
                    if isinstance(msg, ProtocolError):
                        session.send(msg.reply())
                        continue
                    if not self._handle(session, msg):
                        return
                await writer.drain()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            if self.owners.get(session.arm or "") is session:
                del self.owners[session.arm or ""]
            writer.close()
            self.handlers.discard(task)

    def _handle(self, s: Session, req: m.RequestBase) -> bool:
        """Answer one request; False to hang up."""
        s.requests.append(req)
        op = str(getattr(req, "op", ""))
        task = getattr(req, "task", None)
        self.log.append(f"{s.arm} {op}" + (f" {task}" if task else ""))
        if op == self.hang_up_on:
            s.writer.close()
            return False
        if isinstance(req, m.Hello):
            s.send(self._hello(s, req))
            if s.role == "application":
                for ev in self.recovered:
                    s.send(ev)
            for raw in self.after_hello:
                s.writer.write(raw)
            return True
        if s.role is None:
            s.send(m.Reply.fail(req.id, ReturnId.UNAUTHORIZED, "hello first"))
            return True
        if self.refuse is not None:
            reply = self.refuse(req)
            if reply is not None:
                s.send(reply)
                return True
        if op in m.MOTION_OPS:
            return self._command(s, req, op)
        s.send(self._query(s, req))
        return True

    def _hello(self, s: Session, req: m.Hello) -> m.Reply:
        if req.arm is not None and req.arm not in self.arms:
            return m.Reply.fail(req.id, ReturnId.VALUE_ERR, "unknown arm", field="arm")
        expected = (
            self.observer_credential
            if req.role == "observer"
            else self.credentials.get(req.arm or "")
        )
        if expected is not None and req.credential != expected:
            return m.Reply.fail(
                req.id, ReturnId.UNAUTHORIZED, "wrong credential", field="credential"
            )
        if req.role == "application":
            assert req.arm is not None
            if req.arm in self.owners:
                return m.Reply.fail(req.id, ReturnId.NOT_OWNER, "arm owned", field="arm")
            self.owners[req.arm] = s
        s.role, s.arm = req.role, req.arm
        n = len(self.recovered) if req.role == "application" else 0
        info = m.SessionInfo(
            server="fake/0",
            role=req.role,
            arm=req.arm,
            arms=self.arms,
            maxLine=65536,
            recovered=n or None,
        )
        return m.Reply.ok(req.id, session=info)

    def _command(self, s: Session, req: m.RequestBase, op: str) -> bool:
        for ev in self.late_recovered:
            s.send(ev)
        self.late_recovered = []
        if s.role != "application" or s.arm is None:
            s.send(m.Reply.fail(req.id, ReturnId.NOT_OWNER, "observers own no arm"))
            return True
        if isinstance(req, m.MovePTPCartesianAbs):
            p = [row[3] for row in req.carPoint.carPos]
            if math.hypot(*p) > 1.0:
                s.send(
                    m.Reply.fail(req.id, ReturnId.UNREACHABLE, "no IK solution for the target pose")
                )
                self.publish(
                    m.RejectedEvent(
                        arm=s.arm,
                        t=self._now(),
                        cmd=req.id,
                        rc=ReturnId.UNREACHABLE,
                        code="unreachable",
                        reason="no IK solution for the target pose",
                    )
                )
                return True
        if isinstance(req, m.MovePTPJointAbs | m.MovePTPJointRel) and len(req.jointPoints) != 6:
            s.send(
                m.Reply.fail(
                    req.id,
                    ReturnId.VALUE_ERR,
                    f"{len(req.jointPoints)} joint values for 6 joints",
                    field="jointPoints",
                )
            )
            return True
        s.send(m.Reply.ok(req.id))
        if isinstance(req, m.TaskBegin):
            return True
        if not isinstance(req, m.TaskEnd):
            self.publish(m.AcceptedEvent(arm=s.arm, t=self._now(), cmd=req.id))
        if op not in self.silent_ops:
            self.queues[s.arm].put_nowait(_Job(s, req))
        return True

    def _query(self, s: Session, req: m.RequestBase) -> m.Reply:
        if isinstance(req, m.GetState):
            return m.Reply.ok(req.id, state=0x03)
        if isinstance(req, m.GetFeedbackPosJoint):
            return m.Reply.ok(req.id, pos=HOME_Q)
        if isinstance(req, m.GetFeedbackPosCartesian):
            return m.Reply.ok(req.id, pos=TOOL_POSE)
        if isinstance(req, m.GetManipInfo):
            info = m.ManipInfo(
                manufactur="YASKAWA", type="HP3J", axisNum=6, cmdCycle=10, isGripper=True
            )
            return m.Reply.ok(req.id, manipInfo=info)
        if isinstance(req, m.GetBaseOffset):
            return m.Reply.ok(
                req.id, offset=((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, -0.25), (0.0, 0.0, 1.0, 0.0))
            )
        if isinstance(req, m.GetActiveAlarm):
            return m.Reply.ok(req.id, alarms=())
        if isinstance(req, m.GetHome):
            return m.Reply.ok(req.id, jointPoint=HOME_Q)
        if isinstance(req, m.GetMinAccelTimeJoint):
            return m.Reply.ok(req.id, aclTime=0.2)
        if str(getattr(req, "op", "")) in m.PLANNER_NOT_IMPLEMENTED:
            return m.Reply.fail(req.id, ReturnId.NOT_IMPLEMENTED, "not in the fake")
        return m.Reply.ok(req.id)
