"""The Yaskawa adapter's MLI side: the arm's controller endpoint (``docs/protocol.md`` §7) over
TCP, in front of :class:`~cospace.adapters.yaskawa.driver.YaskawaDriver`.

The session rules (``hello``, ownership, request dispatch, reports) are
:class:`cospace.protocol.endpoint.EndpointCore`'s, shared with the simulator; this module is its
:class:`~cospace.protocol.endpoint.ControllerBackend` for a MOTOMAN over HSES
(:class:`YaskawaBackend`) and the asyncio shell (:class:`YaskawaEndpoint`: the TCP listener, the
poll loop). It serves what ``cospace sim`` serves for one arm: ``hello`` (the first
``application`` session owns the arm, ``observer`` sessions get the reports), the motion ops
(``OK`` = accepted into the adapter's queue; ``reportDone`` / ``reportFailed`` with
``feedbackSeq`` when the controller has ended it), ``pause`` / ``resume`` (HSES hold on / off),
``stop`` (hold and drop the queue), ``servoON`` / ``servoOFF``, ``clearAlarms`` (alarm reset and
error cancel), ``getState``, ``getFeedbackPosJoint`` / ``Cartesian``, ``getActiveAlarm``,
``getManipInfo``, ``getBaseOffset``, ``getHome`` / ``goHome``.

Reports: ``reportFeedback`` after every poll (every ``timing.feedback_period_s``; ``seq`` counts
the polls, ``t`` is the controller clock of the measurement: the middle of the poll exchange, s
since the adapter started, times ``speed``), ``reportFault`` when the controller raises an alarm
(``code`` ``alarm``, the reason with the controller's alarm number and text; ``active: false``
once reset) or the HSES link goes down (``link_down``).

**Movement authorities are refused** (``setMovementAuthority`` -> ``NOT_IMPLEMENTED``): HSES has
no link watchdog, so if this process died a moving arm would finish its move instruction with
nothing to hold it at an authority limit or when the authority expires. The daemon then runs the
arm without ``guarded`` release (its holds are the only channel), which ``docs/protocol.md`` §7
provides for. ``docs/adapters.md`` ("Yaskawa") says more.

A link loss does not end commands: the arm may still be moving its last instruction, so the
adapter keeps it and goes on when the link returns (the planner holds the arm as stale
meanwhile).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cospace.adapters.yaskawa.driver import (
    STOPPED_REASON,
    AdapterConfigError,
    MotionRunner,
    Poll,
    YaskawaDriver,
    require_yaskawa,
)
from cospace.adapters.yaskawa.hses import LinkDown
from cospace.protocol import commands as cmds
from cospace.protocol import messages as m
from cospace.protocol.codes import (
    STATE_ALARMED,
    STATE_BUFFER_FULL,
    STATE_MOVING,
    STATE_SERVO_ON,
    ReturnId,
)
from cospace.protocol.endpoint import (
    CloseSession,
    CommandEnded,
    EndpointCore,
    EndpointOutput,
    Send,
)
from cospace.protocol.errors import ProtocolError
from cospace.robots.cell import CellConfig

FloatArray = npt.NDArray[np.float64]

log = logging.getLogger("cospace.adapter.yaskawa")

SERVER_NAME = "cospace-adapter-yaskawa/0.1.0"
QUEUE_LIMIT = 32
"""Commands the adapter holds besides the executing one (as the simulator's controller)."""
READ_CHUNK = 1 << 16
"""Bytes read from a socket at a time."""
MAX_WRITE_BUFFER = 1 << 20
"""Bytes queued towards one peer before it is dropped as a slow reader (as the simulator)."""
NO_AUTHORITY = (
    "HSES has no link watchdog: this adapter takes no movement authorities "
    "(guarded release is refused for Yaskawa arms; docs/adapters.md)"
)


class YaskawaBackend:
    """:class:`~cospace.protocol.endpoint.ControllerBackend` of one MOTOMAN over HSES.

    Queries answer from the latest poll (:attr:`last`); commands act at once by queueing their
    HSES requests on the worker (in order) and the motion runner; a move's end comes later,
    from the polls.  ``t0``: wall clock (monotonic s) of the controller clock's zero.
    """

    def __init__(self, endpoint: YaskawaEndpoint) -> None:
        self.ep = endpoint
        self.driver = endpoint.driver
        self.runner = endpoint.runner
        fk = self.driver.fk
        self._q_min: FloatArray = np.asarray(fk.model.lowerPositionLimit, dtype=np.float64)
        self._q_max: FloatArray = np.asarray(fk.model.upperPositionLimit, dtype=np.float64)
        self._names = tuple(str(n) for n in list(fk.model.names)[1:])
        self._servo_off_asked = False
        """``servoOFF`` was asked and no ``servoON`` since."""

    @property
    def last(self) -> Poll:
        p = self.ep.last
        assert p is not None, "the endpoint listens only after the first poll"
        return p

    def now(self) -> float:
        return self.ep.now()

    def reply_time(self) -> float:
        return self.ep.now()

    def joint_position(self) -> FloatArray:
        return np.array(self.last.q)

    def tool_pose(self) -> FloatArray:
        X: FloatArray = self.ep.arm.X_WB @ self.driver.fk.X_BT(self.last.q)
        return X

    def home_q(self) -> FloatArray:
        home = self.ep.arm.home_q
        return np.zeros(self.driver.nq) if home is None else home

    def joint_names(self) -> Sequence[str]:
        return self._names

    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        return self._q_min, self._q_max

    def manip_info(self) -> m.ManipInfo:
        return m.ManipInfo(
            manufactur="Yaskawa (HSES, cospace adapter)",
            type=self.ep.arm.model,
            axisNum=self.driver.nq,
            cmdCycle=max(1, round(self.ep.cell.timing.feedback_period_s * 1000.0)),
            isGripper=self.ep.y.gripper_io is not None,
        )

    def base_offset(self) -> FloatArray:
        return self.ep.arm.X_WB

    def state_bits(self) -> int:
        p = self.last
        bits = 0
        if p.servo_on:
            bits |= STATE_SERVO_ON
        if p.running:
            bits |= STATE_MOVING
        if p.alarm:
            bits |= STATE_ALARMED
        if self.runner.outstanding > QUEUE_LIMIT:
            bits |= STATE_BUFFER_FULL
        return bits

    def alarms(self) -> Sequence[m.Alarm]:
        p = self.last
        if not p.alarm:
            return ()
        return (m.Alarm(code=p.alarm_code, type="FAULT", description=p.alarm_name),)

    def clear_alarms(self) -> None:
        self.runner._spawn("alarm reset", self.driver.call_reset())

    def servo(self, on: bool) -> list[CommandEnded]:
        # servo off: the controller drops its move; the commands end at rest (from the polls)
        self._servo_off_asked = not on
        self.runner._spawn(f"servo {'on' if on else 'off'}", self.driver.call_servo(on))
        return []

    def servo_is_on(self) -> bool:
        """On by the last poll and not asked off since: a move right after ``servoOFF`` is
        refused even before a poll shows the servo off (found by ``cospace adapter-check``);
        after ``servoON`` motion waits for a poll that shows it on."""
        return self.last.servo_on and not self._servo_off_asked

    def queue_full(self) -> str | None:
        if self.runner.outstanding > QUEUE_LIMIT:
            return f"motion queue full ({QUEUE_LIMIT} commands besides the executing one)"
        return None

    def pause(self) -> None:
        self.runner.pause()

    def resume(self) -> None:
        self.runner.resume()

    def stop(self) -> list[CommandEnded]:
        t, seq = self.now(), self.runner.last_seq
        return [
            CommandEnded(cid, t, reason, ReturnId.NG, seq) for cid, reason in self.runner.stop()
        ]

    def authorize(self, cmd_id: str, limit: float, q_limit: FloatArray, expires: float) -> None:
        raise ProtocolError(ReturnId.NOT_IMPLEMENTED, NO_AUTHORITY)

    def submit(self, cmd_id: str, command: cmds.ControllerCommand) -> ProtocolError | None:
        if isinstance(command, cmds.Gripper) and self.ep.y.gripper_io is None:
            return ProtocolError(
                ReturnId.NOT_IMPLEMENTED, "no gripper: the cell gives no yaskawa.gripper_io"
            )
        self.runner.submit(cmd_id, command)
        return None


@dataclass(eq=False)
class _Connection:
    number: int
    writer: asyncio.StreamWriter = field(repr=False)
    closed: bool = False


class YaskawaEndpoint:
    """Arm ``arm`` of ``cell``: its MLI controller endpoint, driving its controller over HSES.

    ``speed``: controller seconds per wall second (1 for a real controller; the HSES
    emulator's ``--speed`` in tests).  ``host`` / ``port`` override the arm's ``controller``
    address (0 = an ephemeral port: :attr:`port` after :meth:`start`).  ``await start()``
    reads the controller once (it must answer), listens and polls; ``await stop()`` closes
    everything and returns a summary.
    """

    def __init__(
        self,
        cell: CellConfig,
        arm: str,
        *,
        speed: float = 1.0,
        host: str | None = None,
        port: int | None = None,
        driver: YaskawaDriver | None = None,
    ) -> None:
        self.arm, self.y = require_yaskawa(cell, arm)
        if not (math.isfinite(speed) and speed > 0.0):
            raise ValueError(f"speed must be a positive number (got {speed})")
        self.cell = cell
        self.speed = speed
        a_host, a_port = "127.0.0.1", None
        if self.arm.controller is not None:
            a_host, _, text = self.arm.controller.rpartition(":")
            a_port = int(text)
        if port is not None:
            a_port = port
        if a_port is None:
            raise AdapterConfigError(f"arm {arm!r} has no controller address (controller =)")
        self.host = host or a_host.strip("[]") or "127.0.0.1"
        self.port = a_port
        self.driver = driver or YaskawaDriver(self.arm, cell.timing)
        self.runner = MotionRunner(self.driver, self._ended, speed=speed)
        self.runner.on_control_error = self._control_error
        self.backend = YaskawaBackend(self)
        self.core = EndpointCore(
            self.arm.name,
            self.backend,
            server_name=SERVER_NAME,
            arms=(self.arm.name,),
            who="the adapter",
        )
        self.period_wall_s = cell.timing.feedback_period_s / speed
        self.last: Poll | None = None
        self.seq = 0
        self._connections: dict[int, _Connection] = {}
        self._server: asyncio.Server | None = None
        self._poll_task: asyncio.Task[None] | None = None
        self._t0 = time.monotonic()
        self._alarm_active: tuple[int, str] | None = None
        self._link_down = False
        self.polls_failed = 0
        self.done = asyncio.Event()

    def now(self) -> float:
        """Controller clock (s since start, times ``speed``)."""
        return (time.monotonic() - self._t0) * self.speed

    async def start(self) -> None:
        await self.driver.start()
        self._t0 = time.monotonic()
        self.last = await self.driver.poll()
        self._server = await asyncio.start_server(self._serve, self.host, self.port)
        self.port = int(self._server.sockets[0].getsockname()[1])
        log.info("%s: controller endpoint on %s:%d", self.arm.name, self.host, self.port)
        self._poll_task = asyncio.create_task(self._poll_loop(), name="cospace-yaskawa-poll")

    async def stop(self) -> dict[str, Any]:
        self.core.stopping = True
        if self._server is not None:
            self._server.close()
        if self._poll_task is not None:
            self._poll_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._poll_task
        for conn in list(self._connections.values()):
            self._close(conn)
        await self.driver.close()
        self.done.set()
        c = self.core.counters
        return {
            "arm": self.arm.name,
            "polls": self.seq,
            "polls_failed": self.polls_failed,
            "commands_done": c.commands_done,
            "commands_failed": c.commands_failed,
            "hses_timeouts": self.driver.worker.timeouts,
        }

    # --- the poll loop ----------------------------------------------------------------------

    async def _poll_loop(self) -> None:
        next_t = time.monotonic()
        while True:
            next_t += self.period_wall_s
            try:
                poll = await self.driver.poll()
            except (LinkDown, TimeoutError) as err:
                self.polls_failed += 1
                if not self._link_down:
                    self._link_down = True
                    log.warning("%s: HSES link down: %s", self.arm.name, err)
                    reason = f"no answer over HSES: {err}"
                    self._carry_out(self.core.fault(self.now(), "link_down", reason))
            else:
                if self._link_down:
                    self._link_down = False
                    self._carry_out(
                        self.core.fault(self.now(), "link_down", "HSES link back", active=False)
                    )
                self.last = poll
                self.seq += 1
                t = (poll.t - self._t0) * self.speed
                self._carry_out(self.core.feedback(t, self.seq, poll.q))
                self._alarm_edges(poll)
                try:
                    await self.runner.on_poll(poll, self.seq)
                except (LinkDown, TimeoutError) as err:
                    log.warning("%s: %s", self.arm.name, err)
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
            await asyncio.sleep(max(delay, 0.0))

    def _alarm_edges(self, poll: Poll) -> None:
        now = (poll.alarm_code, poll.alarm_name) if poll.alarm else None
        if now == self._alarm_active:
            return
        if self._alarm_active is not None:
            code, name = self._alarm_active
            reason = f"alarm {code} reset: {name}"
            self._carry_out(self.core.fault(self.now(), "alarm", reason, active=False))
        if now is not None:
            log.warning("%s: alarm %d %s", self.arm.name, *now)
            self._carry_out(self.core.fault(self.now(), "alarm", f"alarm {now[0]}: {now[1]}"))
        self._alarm_active = now

    def _ended(self, cmd_id: Any, reason: str | None, rc: int, seq: int | None) -> None:
        out = self.core.finished(str(cmd_id), self.now(), reason=reason, feedback_seq=seq)
        self._carry_out(out)

    def _control_error(self, what: str, err: BaseException | None) -> None:
        self._carry_out(
            self.core.fault(self.now(), "controller_refused", f"{what}: {err}", active=True)
        )

    # --- connections (the shell: bytes in, the core's outputs out) ---------------------------

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peername = writer.get_extra_info("peername")
        peer = f"{peername[0]}:{peername[1]}" if isinstance(peername, tuple) else str(peername)
        conn = _Connection(self.core.connect(peer), writer)
        self._connections[conn.number] = conn
        try:
            while not conn.closed:
                data = await reader.read(READ_CHUNK)
                if not data:
                    break
                self._carry_out(self.core.receive_data(conn.number, data))
        except (ConnectionError, OSError) as err:
            log.info("%s: session %d: %s", self.arm.name, conn.number, err)
        finally:
            self._close(conn)
            self._connections.pop(conn.number, None)
            self.core.disconnect(conn.number)
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    def _carry_out(self, outputs: list[EndpointOutput]) -> None:
        for out in outputs:
            conn = self._connections.get(out.session)
            if conn is None:
                continue
            match out:
                case Send():
                    self._write(conn, out.data)
                case CloseSession():
                    self._close(conn)

    def _write(self, conn: _Connection, data: bytes) -> None:
        if conn.closed:
            return
        try:
            conn.writer.write(data)
        except (ConnectionError, OSError, RuntimeError):
            self._close(conn)
            return
        if conn.writer.transport.get_write_buffer_size() > MAX_WRITE_BUFFER:
            log.warning("%s: session %d reads too slowly: closed", self.arm.name, conn.number)
            self._close(conn)

    @staticmethod
    def _close(conn: _Connection) -> None:
        if not conn.closed:
            conn.closed = True
            with contextlib.suppress(Exception):
                conn.writer.close()


__all__ = ["SERVER_NAME", "STOPPED_REASON", "YaskawaBackend", "YaskawaEndpoint"]
