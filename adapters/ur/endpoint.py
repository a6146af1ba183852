"""The UR adapter's MLI side: the arm's controller endpoint (``docs/protocol.md`` §7) over TCP,
in front of a Universal Robots controller (RTDE + URScript, :mod:`cospace.adapters.ur.driver`).

The session rules are :class:`cospace.protocol.endpoint.EndpointCore`'s; this module is its
:class:`~cospace.protocol.endpoint.ControllerBackend` for a UR (:class:`UrBackend`) and the
asyncio shell (:class:`UrEndpoint`: the listener, the poll loop).

Reports: ``reportFeedback`` after every RTDE read (every ``timing.feedback_period_s``; ``seq``
counts reads, ``t`` is the controller's RTDE ``timestamp``); ``reportFault`` on safety-mode
changes (``protective_stop``, ``emergency_stop`` or ``safety_mode``, with the mode's name;
``active: false`` when back to NORMAL / REDUCED), on robot-mode changes away from RUNNING
(``robot_mode``), and when RTDE goes silent or its connection drops (``link_down``: no read
for 5 feedback periods; ``watchdog_link`` when the RTDE input session that feeds the
controller's watchdog is lost).

With ``[arms.ur] watchdog_register``, each fresh RTDE read is followed by one write of that
input register over the adapter's own RTDE input session (the heartbeat the motion programs'
``rtde_set_watchdog`` watches): no fresh feedback, no heartbeat, and the controller stops the
program by itself.

Served besides the motions: ``pause`` / ``resume`` (``stopj`` / ``stopl``, then the same
target again), ``stop``, ``clearAlarms`` (the dashboard server's ``unlock protective stop``),
``getState`` and the position queries, ``servoOFF`` / ``servoON`` (the adapter's motion enable:
off stops the arm as ``stop`` does and refuses motions; the arm's power and brakes are left to
the dashboard and the pendant).  ``setMovementAuthority`` is ``NOT_IMPLEMENTED``
(``docs/adapters.md``: what a stopped program's motion does is not verified).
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

from cospace.adapters.ur.driver import (
    ROBOT_MODE_NAMES,
    ROBOT_MODE_RUNNING,
    SAFETY_MODE_NAMES,
    STOPPED_REASON,
    AdapterConfigError,
    RtdeLink,
    ScriptLink,
    UrRunner,
    UrState,
    dashboard_command,
    require_ur,
)
from cospace.adapters.ur.rtde_input import RtdeInputError, RtdeInputLink
from cospace.protocol import commands as cmds
from cospace.protocol import messages as m
from cospace.protocol.codes import (
    STATE_ALARMED,
    STATE_BUFFER_FULL,
    STATE_MOVING,
    STATE_SERVO_ON,
    ReturnId,
)
from cospace.protocol.endpoint import CloseSession, CommandEnded, EndpointCore, EndpointOutput, Send
from cospace.protocol.errors import ProtocolError
from cospace.robots.cell import CellConfig
from cospace.robots.fk import ToolFk

FloatArray = npt.NDArray[np.float64]

log = logging.getLogger("cospace.adapter.ur")

SERVER_NAME = "cospace-adapter-ur/0.1.0"
QUEUE_LIMIT = 32
"""Commands the adapter holds besides the executing one (as the simulator's controller)."""
READ_CHUNK = 1 << 16
MAX_WRITE_BUFFER = 1 << 20
LINK_DOWN_PERIODS = 5
"""Feedback periods without a fresh RTDE timestamp before the link counts as down."""
NO_AUTHORITY = (
    "no movement authorities: without the RTDE watchdog a dead adapter leaves the program "
    "running, and with it what the controller's program stop does to a running motion is not "
    "verified (guarded release is refused; docs/adapters.md)"
)


def fault_code(safety_mode: int) -> str:
    """The ``reportFault`` code of a safety mode outside NORMAL / REDUCED."""
    if safety_mode == 3:
        return "protective_stop"
    if safety_mode in (6, 7):
        return "emergency_stop"
    return "safety_mode"


class UrBackend:
    """:class:`~cospace.protocol.endpoint.ControllerBackend` of one UR controller.  Queries
    answer from the latest RTDE read; commands act at once."""

    def __init__(self, endpoint: UrEndpoint) -> None:
        self.ep = endpoint
        self.runner = endpoint.runner
        fk = endpoint.fk
        self._q_min: FloatArray = np.asarray(fk.model.lowerPositionLimit, dtype=np.float64)
        self._q_max: FloatArray = np.asarray(fk.model.upperPositionLimit, dtype=np.float64)
        self._names = tuple(str(n) for n in list(fk.model.names)[1:])

    @property
    def last(self) -> UrState:
        s = self.ep.last
        assert s is not None, "the endpoint listens only after the first read"
        return s

    def now(self) -> float:
        return self.ep.now()

    def reply_time(self) -> float | None:
        # The reports' clock is the controller's (RTDE ``timestamp``); the adapter only
        # extrapolates it between samples, late by the RTDE read latency and jittering with it,
        # which the planner's round trips would take for a clock mismatch.  No stamp: no round
        # trip, so the planner gives this arm no guarded release (docs/adapters.md).
        return None

    def joint_position(self) -> FloatArray:
        return np.array(self.last.q)

    def tool_pose(self) -> FloatArray:
        X: FloatArray = self.ep.arm.X_WB @ self.ep.fk.X_BT(self.last.q)
        return X

    def home_q(self) -> FloatArray:
        home = self.ep.arm.home_q
        return np.zeros(self.ep.fk.nq) if home is None else home

    def joint_names(self) -> Sequence[str]:
        return self._names

    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        return self._q_min, self._q_max

    def manip_info(self) -> m.ManipInfo:
        return m.ManipInfo(
            manufactur="Universal Robots (RTDE + URScript, cospace adapter)",
            type=self.ep.arm.model,
            axisNum=self.ep.fk.nq,
            cmdCycle=max(1, round(self.ep.cell.timing.feedback_period_s * 1000.0)),
            isGripper=self.ep.ur.gripper_tool_output is not None,
        )

    def base_offset(self) -> FloatArray:
        return self.ep.arm.X_WB

    def state_bits(self) -> int:
        s = self.last
        bits = 0
        if self.servo_is_on():
            bits |= STATE_SERVO_ON
        if s.playing:
            bits |= STATE_MOVING
        if not s.safety_ok:
            bits |= STATE_ALARMED
        if self.runner.outstanding > QUEUE_LIMIT:
            bits |= STATE_BUFFER_FULL
        return bits

    def alarms(self) -> Sequence[m.Alarm]:
        s = self.last
        if s.safety_ok:
            return ()
        name = SAFETY_MODE_NAMES.get(s.safety_mode, str(s.safety_mode))
        return (m.Alarm(code=s.safety_mode, type="FAULT", description=f"safety mode {name}"),)

    def clear_alarms(self) -> None:
        self.ep.spawn("unlock protective stop", self.ep.unlock())

    def servo(self, on: bool) -> list[CommandEnded]:
        """The adapter's motion enable, not the arm's power: off stops the arm as ``stop``
        does and refuses motions until on (powering a UR on again needs a brake release, which
        moves the joints: not something to do unattended over the network)."""
        self.ep.motion_enabled = on
        if on:
            return []
        return self.stop()

    def servo_is_on(self) -> bool:
        s = self.last
        return self.ep.motion_enabled and s.robot_mode == ROBOT_MODE_RUNNING and s.safety_ok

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
        if isinstance(command, cmds.Gripper) and self.ep.ur.gripper_tool_output is None:
            return ProtocolError(
                ReturnId.NOT_IMPLEMENTED, "no gripper: the cell gives no ur.gripper_tool_output"
            )
        self.runner.submit(cmd_id, command)
        return None


@dataclass(eq=False)
class _Connection:
    number: int
    writer: asyncio.StreamWriter = field(repr=False)
    closed: bool = False


class UrEndpoint:
    """Arm ``arm`` of ``cell``: its MLI controller endpoint, driving its UR controller.

    ``speed``: controller seconds per wall second (1 for a real controller; the emulator's
    ``--speed`` in tests).  ``host`` / ``port`` override the arm's ``controller`` address (0 =
    an ephemeral port: :attr:`port` after :meth:`start`).  ``await start()`` connects RTDE
    (in a thread: ur-rtde holds the GIL while it connects, so the controller must not be
    served from this process), reads once, listens and polls; ``await stop()`` closes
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
    ) -> None:
        self.arm, self.ur = require_ur(cell, arm)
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
        self.fk = ToolFk(self.arm.model)
        self.period_wall_s = cell.timing.feedback_period_s / speed
        # ur-rtde streams at this rate (wall clock); the adapter reads the latest each period
        # (a little faster than the reads, so that each read finds a fresh package)
        self.rtde = RtdeLink(self.ur, min(500.0, max(10.0, 1.5 / self.period_wall_s)))
        self.script = ScriptLink(self.ur.host, self.ur.script_port)
        self.runner = UrRunner(
            self.arm, self.ur, cell.timing, self.fk, self.script.send, self._ended, speed=speed
        )
        self.runner.on_send_error = self._send_error
        self.watchdog: RtdeInputLink | None = None
        if self.ur.watchdog_register is not None:
            self.watchdog = RtdeInputLink(self.ur.host, self.ur.watchdog_register)
            self.runner.can_move = self._watchdog_down
        self._heartbeat = 0
        self._watchdog_retry_at = 0.0
        self._watchdog_dial: asyncio.Task[None] | None = None
        self._watchdog_fault = False
        self.backend = UrBackend(self)
        self.core = EndpointCore(
            self.arm.name,
            self.backend,
            server_name=SERVER_NAME,
            arms=(self.arm.name,),
            who="the adapter",
        )
        self.last: UrState | None = None
        self.motion_enabled = True
        """``servoON`` / ``servoOFF``: whether the adapter takes motions."""
        self.seq = 0
        self._connections: dict[int, _Connection] = {}
        self._server: asyncio.Server | None = None
        self._poll_task: asyncio.Task[None] | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._t0 = time.monotonic()
        self._safety: int | None = None
        self._robot_mode: int | None = None
        self._link_down = False
        self._last_fresh = time.monotonic()
        self.reads_stale = 0

    def now(self) -> float:
        """The controller's clock (s): its last RTDE timestamp, advanced by the wall clock
        since that read (times ``speed``)."""
        s = self.last
        if s is None:
            return (time.monotonic() - self._t0) * self.speed
        return s.timestamp + (time.monotonic() - s.t_wall) * self.speed

    async def start(self) -> None:
        await asyncio.to_thread(self.rtde.connect)
        if self.watchdog is not None:
            try:
                await self.watchdog.connect()
            except (OSError, TimeoutError, RtdeInputError) as err:
                raise RuntimeError(f"RTDE input session for the watchdog: {err}") from err
        self._t0 = time.monotonic()
        self.last = self.rtde.read()
        # number programs past what the register shows, so that a value an earlier adapter
        # left there never completes a command of this one
        self.runner._next_program = max(self.last.done_register, 0) + 1
        # as if NORMAL and RUNNING before: a controller found stopped is reported at once
        self._safety = 1
        self._robot_mode = ROBOT_MODE_RUNNING
        self._server = await asyncio.start_server(self._serve, self.host, self.port)
        self.port = int(self._server.sockets[0].getsockname()[1])
        log.info("%s: controller endpoint on %s:%d", self.arm.name, self.host, self.port)
        self._poll_task = asyncio.create_task(self._poll_loop(), name="cospace-ur-poll")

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
        await self.script.close()
        if self._watchdog_dial is not None:
            self._watchdog_dial.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._watchdog_dial
        if self.watchdog is not None:
            await self.watchdog.close()
        await asyncio.to_thread(self.rtde.close)
        c = self.core.counters
        return {
            "arm": self.arm.name,
            "reads": self.seq,
            "reads_stale": self.reads_stale,
            "programs_sent": self.script.sent,
            "holds_sent": self.runner.holds_sent,
            "heartbeats": 0 if self.watchdog is None else self.watchdog.writes,
            "commands_done": c.commands_done,
            "commands_failed": c.commands_failed,
        }

    def spawn(self, what: str, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)

        def done(t: asyncio.Task[Any]) -> None:
            self._tasks.discard(t)
            if not t.cancelled() and t.exception() is not None:
                self._send_error(what, t.exception())  # type: ignore[arg-type]

        task.add_done_callback(done)

    async def unlock(self) -> None:
        answer = await dashboard_command(self.ur.host, "unlock protective stop")
        log.info("%s: dashboard: %s", self.arm.name, answer)
        if "releasing" not in answer.lower():
            raise RuntimeError(f"dashboard answered {answer!r}")

    # --- the poll loop ----------------------------------------------------------------------

    async def _poll_loop(self) -> None:
        next_t = time.monotonic()
        while True:
            next_t += self.period_wall_s
            await self._poll_once()
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
            await asyncio.sleep(max(delay, 0.0))

    async def _poll_once(self) -> None:
        if not self.rtde.connected():
            self._set_link_down("RTDE connection lost")
            try:
                await asyncio.to_thread(self.rtde.connect)
            except Exception as err:  # ur-rtde raises RuntimeError on a refused connect
                log.info("%s: RTDE reconnect failed: %s", self.arm.name, err)
            return
        state = self.rtde.read()
        prev = self.last
        if prev is not None and state.timestamp <= prev.timestamp:
            self.reads_stale += 1
            silent = time.monotonic() - self._last_fresh
            if silent > LINK_DOWN_PERIODS * self.period_wall_s:
                self._set_link_down(f"no fresh RTDE data for {silent:.2f} s")
            return
        self._last_fresh = time.monotonic()
        if self._link_down:
            self._link_down = False
            self._carry_out(self.core.fault(self.now(), "link_down", "RTDE back", active=False))
        await self._feed_watchdog()
        self.seq += 1
        self._carry_out(self.core.feedback(state.timestamp, self.seq, state.q))
        self._mode_edges(state)
        await self.runner.on_state(state, self.seq)
        self.last = state

    def _watchdog_down(self) -> str | None:
        if self.watchdog is None or self.watchdog.up:
            return None
        return f"the RTDE input session for the watchdog ({self.watchdog.variable}) is down"

    async def _feed_watchdog(self) -> None:
        """One heartbeat after a fresh read; a lost input session is reported and redialled
        (at most once a second), moves being refused meanwhile."""
        wd = self.watchdog
        if wd is None:
            return
        dialling = self._watchdog_dial is not None and not self._watchdog_dial.done()
        if not wd.up and not dialling and time.monotonic() >= self._watchdog_retry_at:
            # in a task of its own: a dial into a silent network must not stall the reads
            self._watchdog_retry_at = time.monotonic() + 1.0
            self._watchdog_dial = asyncio.get_running_loop().create_task(self._dial_watchdog(wd))
        if wd.up:
            self._heartbeat += 1
            try:
                await wd.write(self._heartbeat)
            except (ConnectionError, OSError) as err:
                log.warning("%s: RTDE input session lost: %s", self.arm.name, err)
        if wd.up == self._watchdog_fault:
            self._watchdog_fault = not wd.up
            text = f"RTDE input session ({wd.variable}): " + ("lost" if not wd.up else "back")
            self._carry_out(self.core.fault(self.now(), "watchdog_link", text, active=not wd.up))

    async def _dial_watchdog(self, wd: RtdeInputLink) -> None:
        try:
            await wd.connect()
        except (OSError, TimeoutError, RtdeInputError) as err:
            log.info("%s: RTDE input session: %s", self.arm.name, err)

    def _set_link_down(self, why: str) -> None:
        if not self._link_down:
            self._link_down = True
            log.warning("%s: %s", self.arm.name, why)
            self._carry_out(self.core.fault(self.now(), "link_down", why))

    def _mode_edges(self, s: UrState) -> None:
        if s.safety_mode != self._safety:
            old = self._safety
            self._safety = s.safety_mode
            name = SAFETY_MODE_NAMES.get(s.safety_mode, str(s.safety_mode))
            if old is not None and old not in (1, 2):
                old_name = SAFETY_MODE_NAMES.get(old, str(old))
                self._carry_out(
                    self.core.fault(
                        self.now(), fault_code(old), f"safety mode {old_name} ended", active=False
                    )
                )
            if not s.safety_ok:
                log.warning("%s: safety mode %s", self.arm.name, name)
                self._carry_out(
                    self.core.fault(self.now(), fault_code(s.safety_mode), f"safety mode {name}")
                )
        if s.robot_mode != self._robot_mode:
            old_mode = self._robot_mode
            self._robot_mode = s.robot_mode
            name = ROBOT_MODE_NAMES.get(s.robot_mode, str(s.robot_mode))
            active = s.robot_mode != ROBOT_MODE_RUNNING
            if active or old_mode is not None:
                self._carry_out(
                    self.core.fault(self.now(), "robot_mode", f"robot mode {name}", active=active)
                )

    def _ended(self, cmd_id: str, reason: str | None, seq: int | None) -> None:
        self._carry_out(self.core.finished(cmd_id, self.now(), reason=reason, feedback_seq=seq))

    def _send_error(self, what: str, err: BaseException) -> None:
        self._carry_out(
            self.core.fault(self.now(), "controller_refused", f"{what}: {err}", active=True)
        )

    # --- connections ------------------------------------------------------------------------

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


__all__ = ["SERVER_NAME", "STOPPED_REASON", "UrBackend", "UrEndpoint"]
