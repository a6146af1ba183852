"""Async client library for the cospace planner daemon (the application side of the MLI).

An application (or an observer) talks to the planner over TCP in JSON Lines
(``docs/protocol.md``)::

    async with await connect("127.0.0.1", 7100, role="application", arm="arm1",
                             credential="arm1-demo-secret", client="candy/1.0") as c:
        async with c.task("serve-1"):                   # taskBegin ... taskEnd, waits taskDone
            await c.move_to_pose_mm_deg(300, -250, 250, 0, 0, 0)
            await c.closeGripper()
        cmd = await c.movePTPJointAbs([0.0, 0.3, -0.3, 0.0, -1.2, 0.0])     # rad
        await c.wait_done(cmd)                           # resolves on ``done``

(``async with connect(...) as c`` works as well.)

Units are the wire's: SI, metres and radians, poses ``X_WT`` as 4x4 homogeneous matrices (m)
or :class:`~cospace.protocol.messages.CarPosWithElbow`.  The only mm/deg entry point is
:meth:`Client.move_to_pose_mm_deg` (the paper's notation, via
:func:`cospace.robots.frames.tool_pose_mm_deg`).

How it works:

- One **reader task** per connection decodes every line the server sends
  (:func:`cospace.protocol.framing.decode_server_message`) and demultiplexes: a reply resolves the
  future of the request it answers (``re``); an event updates the per-command and per-task
  records, then is copied to every event stream.  A line that does not decode, or anything
  unexpected while handling one, is logged and skipped: the reader never dies on server input.
- **Request ids** are integers chosen by the client (1, 2, 3, ...; ``hello`` is 1).
- A reply with ``rc != 0`` raises :class:`CommandRefused` (``rc``, ``code``, ``field``,
  ``reason``) from the method that sent the request.
- **Motion commands** (queued by the planner) return their request id once accepted;
  :meth:`Client.wait_done` resolves on their ``done`` event and raises :class:`CommandFailed`
  on ``failed`` / ``rejected``.  Per-command outcomes are kept apart from the event streams, so
  dropping events from a full stream never loses an outcome an application waits for.
- **Event streams** (:meth:`Client.events`) are bounded: when a consumer falls behind, the
  oldest events are dropped and counted (:attr:`EventStream.dropped`,
  :attr:`Client.dropped_events`).
- **Connection loss** fails every pending request and waiter with :class:`ConnectionLost`
  (a :class:`ConnectionError`) whose ``code`` says why (``closed``, ``connection_lost`` or the
  server's ``closing`` code), naming the cause; a :meth:`Client.wait_done` on a command that
  was accepted but had not ended gets the subclass :class:`CommandOutcomeUnknown`: this
  session cannot tell what became of it; event streams end.
- **After a daemon restart** (a daemon with a command journal), an application's new session
  learns the outcome of its arm's commands the old run left open: ``failed`` events with
  ``recovered: true`` and code ``daemon_restarted``, collected in :attr:`Client.recovered`
  before :func:`connect` returns (they never settle this session's own commands, whose ids
  may be the same numbers).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import logging
import ssl as ssl_module
import weakref
from collections.abc import AsyncIterator, Callable, Coroutine, Generator, Iterable, Sequence
from types import TracebackType
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from cospace.protocol import messages as m
from cospace.protocol.codes import ReturnId, code_name
from cospace.protocol.convert import X_to_carpos, carpos_to_X, hgmatrix_to_X, q_to_jointpos
from cospace.protocol.errors import ProtocolError
from cospace.protocol.framing import LineDecoder, decode_server_message, encode
from cospace.protocol.limits import MAX_LINE
from cospace.robots.frames import tool_pose_mm_deg

__all__ = [
    "DEFAULT_EVENT_BUFFER",
    "DEFAULT_REPLY_TIMEOUT_S",
    "Client",
    "ClientError",
    "CommandError",
    "CommandFailed",
    "CommandOutcomeUnknown",
    "CommandRefused",
    "Connecting",
    "ConnectionLost",
    "EventStream",
    "connect",
]

log = logging.getLogger("cospace.client")

FloatArray = npt.NDArray[np.float64]
Pose = FloatArray | m.CarPosWithElbow
"""A target tool pose: a 4x4 (or 3x4) homogeneous ``X_WT`` in m, or a ``CarPosWithElbow``."""
_T = TypeVar("_T")

DEFAULT_EVENT_BUFFER = 1024
"""Events an :class:`EventStream` (and the client's backlog) holds before dropping the oldest.
A busy two-arm cell sends a few dozen events per command plus observer ``position`` events at a
reduced rate; 1024 is minutes of events for a consumer that keeps up at all."""
DEFAULT_REPLY_TIMEOUT_S = 30.0
"""Seconds to wait for the reply to one request (replies are immediate; motion is not)."""
FINISHED_MEMORY = 4096
"""Outcomes of finished commands and ``taskDone`` flags remembered, so a late
:meth:`Client.wait_done` / :meth:`Client.wait_task` still resolves; the oldest are forgotten."""
_READ_CHUNK = 65536


# ---------------------------------------------------------------------------------------------
# Errors


class ClientError(Exception):
    """Base of the errors this library raises for what the server said."""


class CommandError(ClientError):
    """A request or command did not succeed: ``rc`` / ``code`` and ``reason``."""

    rc: int
    code: str
    reason: str


class CommandRefused(CommandError):
    """The server answered request ``request_id`` (op ``op``) with ``rc != 0``.

    ``rc``: the integer result code (``cospace.protocol.codes.ReturnId``); ``code``: its name
    (``unreachable``, ``VALUE_ERR``, ...); ``field``: the offending field as a dotted path
    (``carPoint.carPos``), None when the whole request is at fault; ``reason``: text for people.
    """

    def __init__(
        self,
        rc: int,
        code: str,
        field: str | None,
        reason: str,
        *,
        op: str = "",
        request_id: m.RequestId | None = None,
    ) -> None:
        where = f" [{field}]" if field else ""
        what = f"{op} refused" if op else "refused"
        super().__init__(f"{what}: {code} ({rc}){where}: {reason}")
        self.rc = rc
        self.code = code
        self.field = field
        self.reason = reason
        self.op = op
        self.request_id = request_id

    @classmethod
    def from_reply(cls, reply: m.Reply, op: str = "") -> CommandRefused:
        """The exception for an error ``reply`` to a request of ``op``."""
        err = reply.error
        return cls(
            int(reply.rc),
            reply.code,
            err.field if err else None,
            err.reason if err else "",
            op=op,
            request_id=reply.re,
        )


class CommandFailed(CommandError):
    """Command ``cmd`` was accepted but did not complete: a ``failed`` event (controller
    failure, ``stop``) or a ``rejected`` one; ``event`` is that event."""

    def __init__(self, event: m.FailedEvent | m.RejectedEvent) -> None:
        super().__init__(
            f"command {event.cmd!r} on {event.arm} {event.event}: {event.code} ({int(event.rc)}): "
            f"{event.reason}"
        )
        self.event = event
        self.cmd = event.cmd
        self.arm = event.arm
        self.rc = int(event.rc)
        self.code = event.code
        self.reason = event.reason


class ConnectionLost(ConnectionError):
    """The connection to the planner ended; every pending request and waiter gets this.

    ``code`` says why: ``closed`` (this client closed it), ``connection_lost`` (end of stream
    or a socket error without a reason from the server, e.g. the daemon was killed), or the
    ``code`` of the server's ``closing`` event (``shutting_down``, ``line_too_long``).
    """

    def __init__(self, message: str, code: str = "connection_lost") -> None:
        super().__init__(message)
        self.code = code


class CommandOutcomeUnknown(ConnectionLost):
    """The connection ended while command ``cmd`` of ``arm`` (accepted) had not ended.

    This session cannot know whether it completed.  ``code`` is ``outcome_unknown``;
    ``cause`` the connection's :attr:`ConnectionLost.code`.  The planner still accounts for
    it: a daemon that keeps running reports it (``done`` / ``failed``) to observers; one that
    was killed and restarted with its journal reports it as ``failed`` with
    ``daemon_restarted`` to the arm's application when it reconnects
    (:attr:`Client.recovered` of the new session, by the same ``cmd`` id).
    """

    def __init__(self, message: str, *, cmd: m.RequestId, arm: str | None, cause: str) -> None:
        super().__init__(message, "outcome_unknown")
        self.cmd = cmd
        self.arm = arm
        self.cause = cause


# ---------------------------------------------------------------------------------------------
# Event streams


class EventStream:
    """An async iterator over the events a :class:`Client` receives, with a bounded buffer.

    Created by :meth:`Client.events`.  Each stream sees every event (streams are independent);
    when its buffer is full the oldest event is dropped and :attr:`dropped` counts it.
    Iteration ends when the connection is closed or lost (after the buffered events).
    """

    def __init__(self, client: Client, maxlen: int, backlog: Iterable[m.EventBase]) -> None:
        self._client = client
        self._buf: collections.deque[m.EventBase] = collections.deque(maxlen=maxlen)
        self._wakeup = asyncio.Event()
        self._closed = False
        self.dropped = 0
        """Events dropped because this stream's buffer was full."""
        for ev in backlog:
            self._push(ev)
        self.dropped = 0  # a backlog longer than the buffer is not a loss of this stream's

    def _push(self, ev: m.EventBase) -> None:
        if len(self._buf) == self._buf.maxlen:
            self.dropped += 1
            self._client._dropped_events += 1
        self._buf.append(ev)
        self._wakeup.set()

    def _end(self) -> None:
        self._closed = True
        self._wakeup.set()

    def __aiter__(self) -> EventStream:
        return self

    async def __anext__(self) -> m.EventBase:
        while not self._buf:
            if self._closed:
                raise StopAsyncIteration
            self._wakeup.clear()
            await self._wakeup.wait()
        return self._buf.popleft()

    async def next(self, timeout: float | None = None) -> m.EventBase:
        """The next event, waiting at most ``timeout`` s (TimeoutError); ConnectionLost at the
        end of the stream."""
        try:
            async with asyncio.timeout(timeout):
                return await self.__anext__()
        except StopAsyncIteration:
            raise ConnectionLost("event stream ended: connection closed") from None

    def pending(self) -> int:
        """Events buffered, not yet read."""
        return len(self._buf)

    def close(self) -> None:
        """Stop receiving events (the buffered ones can still be read)."""
        self._client._streams.discard(self)
        self._end()


# ---------------------------------------------------------------------------------------------
# Per-command and per-task records


class _Outcome:
    """What became of one command (or one task), with the futures waiting for it."""

    __slots__ = ("event", "waiters")

    def __init__(self) -> None:
        self.event: m.EventBase | None = None
        self.waiters: list[asyncio.Future[m.EventBase]] = []

    def settle(self, event: m.EventBase) -> None:
        self.event = event
        for fut in self.waiters:
            if not fut.done():
                fut.set_result(event)
        self.waiters.clear()

    def fail(self, exc: BaseException) -> None:
        for fut in self.waiters:
            if not fut.done():
                fut.set_exception(exc)
        self.waiters.clear()


def _bounded_put(store: collections.OrderedDict[Any, _Outcome], key: Any, value: _Outcome) -> None:
    """Insert ``key``, forgetting the oldest *settled* entries beyond :data:`FINISHED_MEMORY`."""
    store[key] = value
    store.move_to_end(key)
    if len(store) > FINISHED_MEMORY:
        for k in list(store):
            if len(store) <= FINISHED_MEMORY:
                break
            if store[k].event is not None and not store[k].waiters:
                del store[k]


# ---------------------------------------------------------------------------------------------
# The client


class Client:
    """One session with the planner daemon (see the module docstring).

    Create with :func:`connect` / :meth:`Client.connect`.  Attributes after ``hello``:
    :attr:`session` (the server's :class:`~cospace.protocol.messages.SessionInfo`), :attr:`role`,
    :attr:`arm` (None for an observer of every arm), :attr:`arms` (every arm of the cell).
    """

    def __init__(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        *,
        reply_timeout: float | None = DEFAULT_REPLY_TIMEOUT_S,
        event_buffer: int = DEFAULT_EVENT_BUFFER,
    ) -> None:
        if event_buffer < 1:
            raise ValueError(f"event_buffer must be >= 1, got {event_buffer}")
        self._reader = reader
        self._writer = writer
        self._reply_timeout = reply_timeout
        self._event_buffer = event_buffer
        self._ids = itertools.count(1)
        self._pending: collections.OrderedDict[m.RequestId, tuple[str, asyncio.Future[m.Reply]]]
        self._pending = collections.OrderedDict()
        self._commands: collections.OrderedDict[tuple[str | None, m.RequestId], _Outcome]
        self._commands = collections.OrderedDict()
        self._tasks: collections.OrderedDict[tuple[str, str], _Outcome] = collections.OrderedDict()
        self._any_arm_task_waiters: dict[str, list[asyncio.Future[m.EventBase]]] = {}
        self._streams: weakref.WeakSet[EventStream] = weakref.WeakSet()
        self._backlog: collections.deque[m.EventBase] = collections.deque(maxlen=event_buffer)
        self._dropped_events = 0
        self._write_lock = asyncio.Lock()
        self._max_line = MAX_LINE
        self._lost: ConnectionLost | None = None
        self._closing_reason: str | None = None
        self._closing_code: str | None = None
        self._task_cmds: list[m.RequestId] | None = None
        self.bad_lines = 0
        """Lines from the server that did not decode (logged and skipped)."""
        self.recovered: list[m.FailedEvent] = []
        """``failed`` events (``recovered: true``, code ``daemon_restarted``) about this arm's
        commands accepted by an earlier run of the daemon, which it did not see end; complete
        when :func:`connect` returns (``session.recovered`` says how many)."""
        self._recovered_changed = asyncio.Event()
        self.session: m.SessionInfo | None = None
        self.role: m.Role | None = None
        self.arm: str | None = None
        self.arms: tuple[str, ...] = ()
        self._reader_task = asyncio.get_running_loop().create_task(
            self._read_loop(), name="cospace-client-reader"
        )

    # ------------------------------------------------------------------ connecting

    @classmethod
    async def connect(
        cls,
        host: str,
        port: int,
        *,
        role: m.Role,
        arm: str | None = None,
        credential: str | None = None,
        client: str = "cospace-client/0.1",
        ssl: ssl_module.SSLContext | None = None,
        connect_timeout: float | None = 10.0,
        reply_timeout: float | None = DEFAULT_REPLY_TIMEOUT_S,
        event_buffer: int = DEFAULT_EVENT_BUFFER,
    ) -> Client:
        """Open a TCP connection to ``host:port`` and perform ``hello``.

        ``role``: ``application`` (commands ``arm``) or ``observer`` (follows ``arm``, or every
        arm when None); ``credential``: the secret from the cell file's ``[network]``;
        ``client``: free text for the server's logs.  ``connect_timeout`` (s) bounds the TCP
        connect and the ``hello`` reply.  Raises :class:`CommandRefused` when ``hello`` is
        refused (``unauthorized``, ``not_owner``, ``VALUE_ERR``), :class:`OSError` /
        :class:`TimeoutError` when the server cannot be reached.
        """
        async with asyncio.timeout(connect_timeout):
            reader, writer = await asyncio.open_connection(host, port, ssl=ssl)
        self = cls(reader, writer, reply_timeout=reply_timeout, event_buffer=event_buffer)
        try:
            async with asyncio.timeout(connect_timeout):
                reply = await self.call(
                    "hello", role=role, arm=arm, credential=credential, client=client
                )
        except BaseException:
            await self.close()
            raise
        info = reply.session
        self.session = info
        self.role = info.role if info else role
        self.arm = info.arm if info and info.arm is not None else arm
        self.arms = info.arms if info else ()
        if info is not None:
            self._max_line = info.maxLine
        if info is not None and info.recovered:
            try:  # they follow the reply at once
                async with asyncio.timeout(connect_timeout):
                    while len(self.recovered) < info.recovered and self._lost is None:
                        self._recovered_changed.clear()
                        await self._recovered_changed.wait()
            except BaseException:
                await self.close()
                raise
        return self

    async def __aenter__(self) -> Client:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def close(self) -> None:
        """Close the connection; pending requests and waiters fail with :class:`ConnectionLost`
        (``code`` ``closed``)."""
        self._on_lost("connection closed by the client", "closed")
        self._reader_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._reader_task
        self._writer.close()
        with contextlib.suppress(OSError, asyncio.CancelledError):
            await self._writer.wait_closed()

    @property
    def connected(self) -> bool:
        """True until the connection is closed or lost."""
        return self._lost is None

    @property
    def dropped_events(self) -> int:
        """Events dropped, over all event streams, because a stream's buffer was full."""
        return self._dropped_events

    # ------------------------------------------------------------------ requests

    def _next_id(self) -> int:
        return next(self._ids)

    async def call(self, op: str, **arguments: Any) -> m.Reply:
        """Send request ``op`` with ``arguments`` (wire names, SI units) and return its reply.

        The generic form behind every method below; ``None`` arguments are left out.  Raises
        :class:`CommandRefused` when ``rc != 0``, :class:`ConnectionLost`, or
        :class:`TimeoutError` after the reply timeout.  An unknown op or invalid arguments
        raise :class:`ValueError` locally (nothing is sent).
        """
        return await self._call(op, arguments, track=False)

    async def _call(self, op: str, arguments: dict[str, Any], *, track: bool) -> m.Reply:
        cls = m.REQUEST_TYPES.get(op)
        if cls is None:
            raise ValueError(f"unknown op {op!r}")
        if self._lost is not None:
            raise ConnectionLost(str(self._lost), self._lost.code)
        rid = self._next_id()
        args = {k: v for k, v in arguments.items() if v is not None}
        request = cls(id=rid, **args)  # pydantic ValidationError is a ValueError
        line = encode(request, self._max_line)
        fut: asyncio.Future[m.Reply] = asyncio.get_running_loop().create_future()
        self._pending[rid] = (op, fut)
        outcome: _Outcome | None = None
        if track:  # registered before sending: events may follow the reply at once
            outcome = _Outcome()
            _bounded_put(self._commands, (self.arm, rid), outcome)
        try:
            async with self._write_lock:
                self._writer.write(line)
                await self._writer.drain()
            async with asyncio.timeout(self._reply_timeout):
                reply = await fut
        except TimeoutError:
            if outcome is not None:
                self._commands.pop((self.arm, rid), None)
            raise
        except (ConnectionError, OSError) as err:  # TimeoutError (an OSError) is caught above
            if outcome is not None:
                self._commands.pop((self.arm, rid), None)
            if isinstance(err, ConnectionLost):
                raise
            self._on_lost(f"write failed: {err}")
            raise ConnectionLost(f"{op}: {err}") from err
        except BaseException:
            if outcome is not None:
                self._commands.pop((self.arm, rid), None)
            raise
        finally:
            self._pending.pop(rid, None)
        if reply.rc != ReturnId.OK:
            if outcome is not None:
                self._commands.pop((self.arm, rid), None)
            raise CommandRefused.from_reply(reply, op)
        return reply

    async def _command(self, op: str, wait: bool, **arguments: Any) -> int:
        """Send a queued command; its request id once accepted (after ``done`` if ``wait``)."""
        reply = await self._call(op, arguments, track=True)
        rid = reply.re
        assert isinstance(rid, int)
        if self._task_cmds is not None:
            self._task_cmds.append(rid)
        if wait:
            await self.wait_done(rid)
        return rid

    # ------------------------------------------------------------------ motion commands

    async def movePTPCartesianAbs(
        self, X_WT: Pose, *, elbow: float = 0.0, structFlag: int = 0, wait: bool = False
    ) -> int:
        """PTP move of the tool frame to ``X_WT`` (4x4 or 3x4 matrix in W, m; or a
        ``CarPosWithElbow``).  Returns the command id once accepted; with ``wait``, after its
        ``done`` event (:class:`CommandFailed` if it fails)."""
        return await self._command(
            "movePTPCartesianAbs", wait, carPoint=_carpos(X_WT, elbow, structFlag)
        )

    async def movePTPCartesianRel(
        self, X_TT: Pose, *, elbow: float = 0.0, structFlag: int = 0, wait: bool = False
    ) -> int:
        """PTP move to the pose ``X_TT`` given in the *current tool frame* (m):
        ``X_WT' = X_WT @ X_TT``.  Returns the command id (see :meth:`movePTPCartesianAbs`)."""
        return await self._command(
            "movePTPCartesianRel", wait, carPoint=_carpos(X_TT, elbow, structFlag)
        )

    async def movePTPJointAbs(self, q: Sequence[float] | FloatArray, *, wait: bool = False) -> int:
        """PTP move to joint angles ``q`` (rad, one per axis).  Returns the command id."""
        return await self._command("movePTPJointAbs", wait, jointPoints=_joints(q))

    async def movePTPJointRel(self, dq: Sequence[float] | FloatArray, *, wait: bool = False) -> int:
        """PTP move by ``dq`` (rad, one per axis) from the current joint angles."""
        return await self._command("movePTPJointRel", wait, jointPoints=_joints(dq))

    async def move_to_pose_mm_deg(
        self,
        x: float,
        y: float,
        z: float,
        roll: float = 0.0,
        pitch: float = 0.0,
        yaw: float = 0.0,
        *,
        wait: bool = False,
    ) -> int:
        """PTP move to the paper's notation: (x, y, z) in mm and (roll, pitch, yaw) in degrees,
        in W, relative to "tool down" (see :func:`cospace.robots.frames.tool_pose_mm_deg`)."""
        return await self.movePTPCartesianAbs(
            tool_pose_mm_deg(x, y, z, roll, pitch, yaw), wait=wait
        )

    async def goHome(self, *, wait: bool = False) -> int:
        """PTP move to the home configuration (from the cell file).  Returns the command id."""
        return await self._command("goHome", wait)

    async def openGripper(self, *, wait: bool = False) -> int:
        """Open the gripper (queued like a motion).  Returns the command id."""
        return await self._command("openGripper", wait)

    async def closeGripper(self, *, wait: bool = False) -> int:
        """Close the gripper (queued like a motion).  Returns the command id."""
        return await self._command("closeGripper", wait)

    async def moveGripper(self, angleRatio: int, *, wait: bool = False) -> int:
        """Gripper opening ``angleRatio`` in % (the planner supports 0 = closed, 100 = open)."""
        return await self._command("moveGripper", wait, angleRatio=angleRatio)

    async def dwell(self, seconds: float, *, wait: bool = False) -> int:
        """Stay in place for ``seconds`` (s, 0..3600), queued like a motion."""
        return await self._command("dwell", wait, seconds=float(seconds))

    # ------------------------------------------------------------------ tasks (paper §3.4)

    async def taskBegin(self, task: str) -> None:
        """The commands that follow belong to ``task``; forgets an earlier ``taskDone`` of the
        same name on this arm, so :meth:`wait_task` waits for the new one."""
        await self.call("taskBegin", task=task)
        rec = self._tasks.get((self.arm or "", task))
        if rec is not None and rec.event is not None:
            del self._tasks[(self.arm or "", task)]

    async def taskEnd(self, task: str) -> int:
        """End of ``task``: a ``taskDone`` event follows once all its commands are done
        (:meth:`wait_task`).  Returns the request id."""
        reply = await self.call("taskEnd", task=task)
        assert isinstance(reply.re, int)
        return reply.re

    @contextlib.asynccontextmanager
    async def task(
        self, name: str, *, wait: bool = True, timeout: float | None = None
    ) -> AsyncIterator[str]:
        """``async with c.task("serve-1"): ...``: ``taskBegin`` before the block, ``taskEnd``
        after it.

        With ``wait`` (default) the exit also waits until every command sent in the block is
        done and the ``taskDone`` event arrived (at most ``timeout`` s), raising
        :class:`CommandFailed` if one of them failed.  If the block raises, ``taskEnd`` is
        **not** sent: no task-finished flag is raised for a task that did not finish.
        """
        if self._task_cmds is not None:
            raise RuntimeError("tasks do not nest: one task at a time per session")
        await self.taskBegin(name)
        cmds: list[m.RequestId] = []
        self._task_cmds = cmds
        try:
            yield name
        finally:
            self._task_cmds = None
        await self.taskEnd(name)
        if wait:
            async with asyncio.timeout(timeout):
                for cmd in cmds:
                    await self.wait_done(cmd)
                await self.wait_task(name)

    # ------------------------------------------------------------------ motion control

    async def pause(self) -> None:
        """Hold the arm's current motion and queue."""
        await self.call("pause")

    async def resume(self) -> None:
        """Continue after :meth:`pause`."""
        await self.call("resume")

    async def stop(self) -> None:
        """Stop and discard queued commands (each gets a ``failed`` event)."""
        await self.call("stop")

    # ------------------------------------------------------------------ state and information

    async def getFeedbackPosJoint(self) -> tuple[float, ...]:
        """The arm's measured joint angles (rad)."""
        pos = (await self.call("getFeedbackPosJoint")).pos
        if not isinstance(pos, tuple):
            raise ClientError("getFeedbackPosJoint: reply without joint positions")
        return pos

    async def getFeedbackPosCartesian(self) -> m.CarPosWithElbow:
        """The tool pose ``X_WT`` (m) from the latest feedback, as ``CarPosWithElbow``."""
        pos = (await self.call("getFeedbackPosCartesian")).pos
        if not isinstance(pos, m.CarPosWithElbow):
            raise ClientError("getFeedbackPosCartesian: reply without a pose")
        return pos

    async def get_tool_pose(self) -> FloatArray:
        """The tool pose ``X_WT`` as a 4x4 matrix (m)."""
        return carpos_to_X(await self.getFeedbackPosCartesian())

    async def getState(self) -> int:
        """``getState`` bit flags: ``cospace.protocol.codes.STATE_SERVO_ON`` (0x01),
        ``STATE_MOVING`` (0x02), ``STATE_ALARMED`` (0x04), ``STATE_BUFFER_FULL`` (0x08), and from
        the planner ``STATE_RECOVERING`` (0x10: it has not read back every arm's position yet)."""
        return _need(await self.call("getState"), "state", int)

    async def getStatus(self) -> m.PlannerStatus:
        """The planner daemon's state for operators (cospace extension): ``starting`` /
        ``recovering`` / ``running`` / ``stopping`` with the reason, every arm's status, and
        the commands of an earlier run reported as ``daemon_restarted``."""
        return _need(await self.call("getStatus"), "status", m.PlannerStatus)

    async def getManipInfo(self) -> m.ManipInfo:
        """Manufacturer, type, axis count, command cycle (ms), gripper."""
        return _need(await self.call("getManipInfo"), "manipInfo", m.ManipInfo)

    async def getActiveAlarm(self) -> tuple[m.Alarm, ...]:
        """The active alarms."""
        return _need(await self.call("getActiveAlarm"), "alarms", tuple)

    async def getSoftLimitJoint(self) -> tuple[m.LimitValue, ...]:
        """Per joint ``{upper, lower}`` (rad)."""
        return _need(await self.call("getSoftLimitJoint"), "softLimit", tuple)

    async def getSoftLimitCartesian(self) -> tuple[m.LimitValue, m.LimitValue, m.LimitValue]:
        """``(xLimit, yLimit, zLimit)`` of the workspace box in W (m)."""
        reply = await self.call("getSoftLimitCartesian")
        return (
            _need(reply, "xLimit", m.LimitValue),
            _need(reply, "yLimit", m.LimitValue),
            _need(reply, "zLimit", m.LimitValue),
        )

    async def getBaseOffset(self) -> FloatArray:
        """The arm's base pose ``X_WB`` as a 4x4 matrix (m)."""
        return hgmatrix_to_X(_need(await self.call("getBaseOffset"), "offset", tuple))

    async def getMaxSpeedCartesian(self) -> m.CartesianSpeed:
        """Maximum tool speed: ``translation`` (m/s), ``rotation`` (rad/s)."""
        speed = (await self.call("getMaxSpeedCartesian")).speed
        if not isinstance(speed, m.CartesianSpeed):
            raise ClientError("getMaxSpeedCartesian: reply without a Cartesian speed")
        return speed

    async def getMaxSpeedJoint(self) -> tuple[float, ...]:
        """Maximum joint speeds (rad/s per joint)."""
        speed = (await self.call("getMaxSpeedJoint")).speed
        if not isinstance(speed, tuple):
            raise ClientError("getMaxSpeedJoint: reply without joint speeds")
        return speed

    async def getMinAccelTimeCartesian(self) -> float:
        """Minimum acceleration time of Cartesian moves (s)."""
        return _need(await self.call("getMinAccelTimeCartesian"), "aclTime", float)

    async def getMinAccelTimeJoint(self) -> float:
        """Minimum acceleration time of joint moves (s)."""
        return _need(await self.call("getMinAccelTimeJoint"), "aclTime", float)

    async def getHome(self) -> tuple[float, ...]:
        """The home configuration (rad)."""
        return _need(await self.call("getHome"), "jointPoint", tuple)

    # ------------------------------------------------------------------ servo, alarms, speed

    async def servoON(self) -> None:
        """Servo on (forwarded to the controller)."""
        await self.call("servoON")

    async def servoOFF(self) -> None:
        """Servo off (forwarded to the controller)."""
        await self.call("servoOFF")

    async def clearAlarms(self) -> None:
        """Clear the controller's alarms."""
        await self.call("clearAlarms")

    async def setSpeedCartesian(self, spdRatio: int) -> None:
        """Cartesian speed in % (0..100) of the maximum."""
        await self.call("setSpeedCartesian", spdRatio=spdRatio)

    async def setSpeedJoint(self, spdRatio: int) -> None:
        """Joint speed in % (0..100) of the maximum."""
        await self.call("setSpeedJoint", spdRatio=spdRatio)

    # ------------------------------------------------------------------ waiting

    async def wait_done(
        self, cmd: m.RequestId, *, arm: str | None = None, timeout: float | None = None
    ) -> m.DoneEvent:
        """Wait for the ``done`` event of command ``cmd`` (its request id) on ``arm`` (default:
        this session's arm); at most ``timeout`` s.

        Returns the event; raises :class:`CommandFailed` on ``failed`` / ``rejected``,
        :class:`CommandOutcomeUnknown` (a :class:`ConnectionLost`) if the connection ends
        first.  Outcomes of this session's own
        commands are remembered, so waiting after the fact resolves at once; for other
        commands (e.g. an observer's) only events from now on count.
        """
        key = (arm if arm is not None else self.arm, cmd)
        outcome = self._commands.get(key)
        if outcome is None:
            outcome = _Outcome()
            _bounded_put(self._commands, key, outcome)
        ev = await self._await_outcome(outcome, timeout, key)
        if isinstance(ev, m.FailedEvent | m.RejectedEvent):
            raise CommandFailed(ev)
        assert isinstance(ev, m.DoneEvent)
        return ev

    async def wait_task(
        self, task: str, *, arm: str | None = None, timeout: float | None = None
    ) -> m.TaskDoneEvent:
        """Wait for the ``taskDone`` event of ``task`` on ``arm`` (default: this session's arm;
        an observer of every arm without ``arm`` takes the first arm to report it).

        A ``taskDone`` seen since connecting (and, for this session's own arm, since its last
        ``taskBegin`` of that name) resolves at once.  Raises :class:`ConnectionLost` if the
        connection ends first, TimeoutError after ``timeout`` s.
        """
        arm = arm if arm is not None else self.arm
        if arm is None:
            for (_arm, name), seen in self._tasks.items():
                if name == task and isinstance(seen.event, m.TaskDoneEvent):
                    return seen.event
            if self._lost is not None:
                raise ConnectionLost(str(self._lost), self._lost.code)
            fut: asyncio.Future[m.EventBase] = asyncio.get_running_loop().create_future()
            self._any_arm_task_waiters.setdefault(task, []).append(fut)
            try:
                async with asyncio.timeout(timeout):
                    ev = await fut
            finally:
                waiters = self._any_arm_task_waiters.get(task, [])
                if fut in waiters:
                    waiters.remove(fut)
                if not waiters:
                    self._any_arm_task_waiters.pop(task, None)
        else:
            key = (arm, task)
            rec = self._tasks.get(key)
            if rec is None:
                rec = _Outcome()
                _bounded_put(self._tasks, key, rec)
            ev = await self._await_outcome(rec, timeout)
        assert isinstance(ev, m.TaskDoneEvent)
        return ev

    async def _await_outcome(
        self,
        outcome: _Outcome,
        timeout: float | None,
        command: tuple[str | None, m.RequestId] | None = None,
    ) -> m.EventBase:
        if outcome.event is not None:
            return outcome.event
        if self._lost is not None:
            if command is not None:
                raise self._outcome_unknown(*command)
            raise ConnectionLost(str(self._lost), self._lost.code)
        fut: asyncio.Future[m.EventBase] = asyncio.get_running_loop().create_future()
        outcome.waiters.append(fut)
        try:
            async with asyncio.timeout(timeout):
                return await fut
        finally:
            if fut in outcome.waiters:
                outcome.waiters.remove(fut)

    def events(self, *, backlog: bool = True, maxlen: int | None = None) -> EventStream:
        """A new :class:`EventStream` of the events this session receives.

        With ``backlog`` (default) it starts with the most recent events received since
        connecting (up to the buffer size), so nothing between ``hello`` and this call is
        missed; ``backlog=False`` starts with the next event.  ``maxlen`` bounds its buffer
        (default: the client's ``event_buffer``); when full, the oldest events are dropped and
        counted.
        """
        stream = EventStream(self, maxlen or self._event_buffer, self._backlog if backlog else ())
        if self._lost is not None:
            stream._end()
        else:
            self._streams.add(stream)
        return stream

    # ------------------------------------------------------------------ the reader

    async def _read_loop(self) -> None:
        decoder = LineDecoder(max_line=MAX_LINE)
        reason = "connection closed by the server"
        try:
            while True:
                data = await self._reader.read(_READ_CHUNK)
                if not data:
                    for err in decoder.feed_eof():
                        self._bad_line(err)
                    break
                for item in decoder.feed(data):
                    if isinstance(item, ProtocolError):
                        self._bad_line(item)  # an over-long line: skipped, decoding resumes
                        continue
                    try:
                        self._handle_line(item)
                    except Exception:  # a bug here must not stop the reader
                        log.exception("error handling a line from the server: %.200r", item)
        except asyncio.CancelledError:
            raise
        except (ConnectionError, OSError) as err:
            reason = f"connection lost: {err}"
        except Exception as err:  # pragma: no cover - defensive
            log.exception("client reader failed")
            reason = f"client reader failed: {err!r}"
        self._on_lost(reason)

    def _bad_line(self, err: ProtocolError) -> None:
        self.bad_lines += 1
        log.warning("skipping a bad line from the server: %s", err)

    def _handle_line(self, line: bytes) -> None:
        msg = decode_server_message(line, max_line=MAX_LINE)
        if isinstance(msg, ProtocolError):
            self._bad_line(msg)
            return
        if isinstance(msg, m.Reply):
            self._on_reply(msg)
        else:
            self._on_event(msg)

    def _on_reply(self, reply: m.Reply) -> None:
        key = reply.re
        if key is None:
            # Replies come in request order: a reply to a line whose id the server could not
            # read answers the oldest outstanding request.
            if not self._pending:
                log.warning("reply without id and no request outstanding: %s", reply.code)
                return
            key = next(iter(self._pending))
        entry = self._pending.get(key)
        if entry is None:
            log.debug("reply to a request no longer waited for: re=%r", reply.re)
            return
        _op, fut = entry
        if not fut.done():
            fut.set_result(reply)

    def _on_event(self, ev: m.EventBase) -> None:
        if isinstance(ev, m.FailedEvent) and ev.recovered:
            # about an earlier run's command: never this session's, even under the same id
            self.recovered.append(ev)
            self._recovered_changed.set()
        elif isinstance(ev, m.DoneEvent | m.FailedEvent | m.RejectedEvent):
            outcome = self._commands.get((ev.arm, ev.cmd))
            if outcome is not None and outcome.event is None:
                outcome.settle(ev)
        elif isinstance(ev, m.TaskDoneEvent):
            key = (ev.arm, ev.task)
            rec = self._tasks.get(key)
            if rec is None or rec.event is not None:
                rec = _Outcome()
                _bounded_put(self._tasks, key, rec)
            rec.settle(ev)
            for fut in self._any_arm_task_waiters.pop(ev.task, []):
                if not fut.done():
                    fut.set_result(ev)
        elif isinstance(ev, m.ClosingEvent):
            self._closing_code = ev.code
            self._closing_reason = f"{ev.code} ({int(ev.rc)}): {ev.reason}"
            log.info("server is closing the session: %s", self._closing_reason)
        self._backlog.append(ev)
        for stream in list(self._streams):
            stream._push(ev)

    def _outcome_unknown(self, arm: str | None, cmd: m.RequestId) -> CommandOutcomeUnknown:
        lost = self._lost
        cause = lost.code if lost is not None else "connection_lost"
        return CommandOutcomeUnknown(
            f"command {cmd!r} on {arm}: outcome unknown, the connection ended before it did: "
            f"{lost}",
            cmd=cmd,
            arm=arm,
            cause=cause,
        )

    def _on_lost(self, reason: str, code: str = "connection_lost") -> None:
        if self._lost is not None:
            return
        if self._closing_code is not None:
            code = self._closing_code
        if self._closing_reason is not None:
            reason = f"{reason} (server said: {self._closing_reason})"
        self._lost = exc = ConnectionLost(reason, code)
        self._recovered_changed.set()
        for _op, fut in list(self._pending.values()):
            if not fut.done():
                fut.set_exception(ConnectionLost(f"{_op}: {reason}", code))
        for (arm, cmd), outcome in list(self._commands.items()):
            if outcome.waiters:
                outcome.fail(self._outcome_unknown(arm, cmd))
        for rec in list(self._tasks.values()):
            rec.fail(exc)
        for waiters in self._any_arm_task_waiters.values():
            for waiter in waiters:
                if not waiter.done():
                    waiter.set_exception(exc)
        self._any_arm_task_waiters.clear()
        for stream in list(self._streams):
            stream._end()
        self._streams.clear()


# ---------------------------------------------------------------------------------------------
# connect(): awaitable and async context manager


class Connecting:
    """What :func:`connect` returns: ``await connect(...)`` gives a connected :class:`Client`;
    ``async with connect(...) as c`` connects and closes it at the end of the block."""

    def __init__(self, factory: Callable[[], Coroutine[Any, Any, Client]]) -> None:
        self._factory = factory
        self._client: Client | None = None

    def __await__(self) -> Generator[Any, None, Client]:
        return self._factory().__await__()

    async def __aenter__(self) -> Client:
        self._client = await self
        return self._client

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._client is not None:
            await self._client.close()


def connect(
    host: str,
    port: int,
    *,
    role: m.Role,
    arm: str | None = None,
    credential: str | None = None,
    client: str = "cospace-client/0.1",
    ssl: ssl_module.SSLContext | None = None,
    connect_timeout: float | None = 10.0,
    reply_timeout: float | None = DEFAULT_REPLY_TIMEOUT_S,
    event_buffer: int = DEFAULT_EVENT_BUFFER,
) -> Connecting:
    """Connect to the planner and perform ``hello`` (see :meth:`Client.connect`).

    ``async with await connect(...) as c`` and ``async with connect(...) as c`` both work.
    """

    def factory() -> Coroutine[Any, Any, Client]:
        return Client.connect(
            host,
            port,
            role=role,
            arm=arm,
            credential=credential,
            client=client,
            ssl=ssl,
            connect_timeout=connect_timeout,
            reply_timeout=reply_timeout,
            event_buffer=event_buffer,
        )

    return Connecting(factory)


# ---------------------------------------------------------------------------------------------
# helpers


def _carpos(X: Pose, elbow: float, structFlag: int) -> m.CarPosWithElbow:
    if isinstance(X, m.CarPosWithElbow):
        return X
    return X_to_carpos(np.asarray(X, dtype=np.float64), elbow=elbow, structFlag=structFlag)


def _joints(q: Sequence[float] | FloatArray) -> tuple[float, ...]:
    return q_to_jointpos(np.asarray(q, dtype=np.float64))


def _need(reply: m.Reply, field: str, typ: type[_T]) -> _T:
    """Result field ``field`` of ``reply``, which must be a ``typ``."""
    value = getattr(reply, field)
    if not isinstance(value, typ):
        raise ClientError(f"reply {reply.re!r} ({code_name(reply.rc)}) lacks {field!r}")
    return value
