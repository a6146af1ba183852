"""The daemon's connection to one arm's controller (simulator or real controller adapter).

Towards a controller the planner is the application (docs/protocol.md §7): it connects to the
arm's ``controller`` endpoint, says ``hello``, sends released commands as MLI requests and
receives replies and pushed reports (feedback, done, failed, faults).  The link reconnects with
exponential backoff.  Safety on the link:

- a lost link frees nothing: the planner is told (``link_lost``), a command in flight ends as
  failed with an unknown outcome and the arm's position becomes unknown, which holds every
  release until the arm is seen standing again;
- after a reconnect, feedback reaches the planner only once the controller says the arm is not
  moving (``getState``), so the reservation is rebuilt from a standing position;
- ``reportDone`` / ``reportFailed`` pass their ``feedbackSeq`` (renumbered like the reports),
  so reports measured before a completion but delivered after it are not used as the position.

Supervision: the link's task never ends but by :meth:`ControllerLink.close`.  An unexpected
exception in a connection (a bug, or a client write failing in a path the link runs, as once a
dead observer's socket under uvloop did) is logged with its traceback and treated as a lost
connection: the planner is told (``link_lost``, releases held) and the link redials.  Should the
task itself die, its exception is retrieved and logged, the arm is held as lost, and the task is
started again after ``reconnect_initial_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from cospace.protocol import messages as m
from cospace.protocol.codes import STATE_MOVING, ReturnId
from cospace.protocol.commands import ControllerCommand
from cospace.protocol.convert import command_to_request, jointpos_to_q
from cospace.protocol.errors import LineTooLong, ProtocolError
from cospace.protocol.framing import LineDecoder, decode_controller_message, encode
from cospace.server.daemon.outputs import DaemonOutput, SendCommand, SendControl

if TYPE_CHECKING:
    from cospace.server.daemon.service import PlannerDaemon

log = logging.getLogger("cospace.link")

REQUEST_TIMEOUT_S = 5.0
"""How long (wall s) a forwarded request may wait for the controller's reply."""
STILL_POLL_S = 0.05
CLOCK_PROBE_S = 1.0
"""Wall seconds between the link's clock probes (a ``getState`` round trip); the offset's
bound widens by the drift bound (100 ppm) in between: 0.1 ms."""
"""Period (wall s) of ``getState`` polls while waiting for a standing arm after a reconnect."""


class ControllerLink:
    """One arm's controller connection, owned by the daemon (runs as one task)."""

    def __init__(self, daemon: PlannerDaemon, arm: str, host: str, port: int) -> None:
        self.daemon = daemon
        self.arm = arm
        self.host = host
        self.port = port
        self.connected = False
        self.q_latest: np.ndarray | None = None
        self.seq_latest: int | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._next_id = 0
        self._pending: dict[str, asyncio.Future[m.Reply]] = {}
        self._sent_at: dict[str, float] = {}
        """Request id -> planner time (s) it was written: its reply's ``t`` (the controller's
        clock) makes a round trip (``Planner.clock_round_trip``)."""
        self.round_trips = 0
        """Round trips measured (every reply that carries the controller's time)."""
        self._released: set[str] = set()
        self._task: asyncio.Task[None] | None = None
        self._withhold_feedback = False
        self._seq_offset: int | None = None
        """Added to a report's ``seq`` to number it for the planner; fixed at each connection's
        first report (see :meth:`_planner_seq`)."""
        self._seq_planner: int | None = None
        """The last sequence number passed to the planner."""
        self._closing = False
        self.reports = 0
        self.restarts = 0
        """How often the link's task died and was started again (see :meth:`_supervise`)."""
        self.crashes = 0
        """Connections ended by an unexpected exception (logged with its traceback)."""

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Start the connect/read loop."""
        if self._closing:
            return
        self._task = asyncio.get_running_loop().create_task(self._run(), name=f"link-{self.arm}")
        self._task.add_done_callback(self._supervise)

    def _supervise(self, task: asyncio.Task[None]) -> None:
        """The link's task ended: unless closing, retrieve and log why, hold the arm as lost
        (fail closed: nothing freed, nothing released) and start the task again."""
        err = None if task.cancelled() else task.exception()  # retrieved: never "unretrieved"
        if self._closing or task is not self._task:
            return
        log.error(
            "controller link %s task ended (%s): restarting it in %.1f s",
            self.arm,
            "cancelled" if err is None else repr(err),
            self.daemon.config.network.reconnect_initial_s,
            exc_info=err,
        )
        self.restarts += 1
        try:
            self._on_lost()
        except Exception:  # the arm is held by link_lost even if telling a client failed
            log.exception("controller link %s: reporting the loss failed", self.arm)
        asyncio.get_running_loop().call_later(
            self.daemon.config.network.reconnect_initial_s, self.start
        )

    async def close(self) -> None:
        """Close the connection and stop reconnecting."""
        self._closing = True
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
        if self._writer is not None:
            self._writer.close()

    async def _run(self) -> None:
        net = self.daemon.config.network
        delay = net.reconnect_initial_s
        first = True
        while not self._closing:
            try:
                reader, writer = await asyncio.open_connection(self.host, self.port)
            except OSError as err:
                if first:
                    log.info(
                        "controller %s at %s:%d not reachable: %s",
                        self.arm,
                        self.host,
                        self.port,
                        err,
                    )
                    first = False
                await asyncio.sleep(delay)
                delay = min(delay * 2.0, net.reconnect_max_s)
                continue
            first = True
            crashed = False
            try:
                await self._session(reader, writer)
            except (ConnectionError, OSError, asyncio.IncompleteReadError) as err:
                log.warning("controller link %s lost: %s", self.arm, err)
            except Exception:  # a bug must not end the link for good: lost, redial
                self.crashes += 1
                crashed = True
                log.exception("controller link %s: unexpected error, reconnecting", self.arm)
            finally:
                writer.close()
                self._on_lost()
            if crashed:  # not at once: a fault that repeats at every connection would spin
                await asyncio.sleep(delay)
                delay = min(delay * 2.0, net.reconnect_max_s)
            else:
                delay = net.reconnect_initial_s

    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writer = writer
        # Withhold feedback from the first byte: reports may follow the hello reply in the same
        # read, before this coroutine resumes and decides whether the arm must be seen still.
        self._withhold_feedback = True
        self._seq_offset = None
        reader_task = asyncio.get_running_loop().create_task(self._read(reader))
        try:
            reply = await self.request(
                m.Hello(
                    id=self._new_id("hello"),
                    role="application",
                    arm=self.arm,
                    client="cospace-planner",
                )
            )
            if reply.rc != ReturnId.OK:
                raise ConnectionError(f"controller refused hello: {reply.code}")
            self.connected = True
            had_motion = not self.daemon.core.position_known(self.arm)
            self._withhold_feedback = had_motion
            log.info("controller link %s up (%s:%d)", self.arm, self.host, self.port)
            authorities = reply.session is not None and reply.session.authorities is True
            d = self.daemon
            d.carry_out(d.core.link_up(self.arm, d.now(), authorities=authorities))
            probe = asyncio.get_running_loop().create_task(self._probe_clock())
            try:
                if had_motion:
                    await self._stop_before_read_back()
                    await self._wait_standing()
                await reader_task
            finally:
                probe.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await probe
        finally:
            reader_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await reader_task

    async def _probe_clock(self) -> None:
        """A round trip every :data:`CLOCK_PROBE_S` (``getState``; every other reply counts
        too): the controller's clock offset stays tightly bounded while the link is quiet."""
        while self.connected:
            await asyncio.sleep(CLOCK_PROBE_S)
            try:
                await self.request(m.GetState(id=self._new_id("clock")))
            except TimeoutError:
                continue
            except ConnectionError:
                return

    async def _stop_before_read_back(self) -> None:
        """After a restart or a lost link, with the arm's position unknown: ``stop`` first.

        The controller may still hold a motion the planner no longer knows as its own — paused
        by a hold, latched by an expired authority, or queued — and a later ``resume`` (the arm
        is resumed, not a motion) or the queue would run it unreserved.  Stopped, it brakes
        along its path inside the reservation kept for it, every queued command is discarded
        (``reportFailed``, ignored: those commands already failed), and only then is the arm
        read back.  A refusal is logged; the arm is read back all the same (nothing is
        released until it is seen standing)."""
        try:
            reply = await self.request(m.Stop(id=self._new_id("stop")))
        except TimeoutError:
            log.warning("%s: stop before read-back unanswered", self.arm)
            return
        if reply.rc != ReturnId.OK:
            why = reply.error.reason if reply.error else reply.code
            log.warning("%s: controller refused the stop before read-back: %s", self.arm, why)

    async def _wait_standing(self) -> None:
        """After a reconnect: withhold feedback until the controller reports the arm still."""
        while self.connected:
            try:
                reply = await self.request(m.GetState(id=self._new_id("state")))
            except (TimeoutError, ConnectionError):
                return
            if (
                reply.rc == ReturnId.OK
                and reply.state is not None
                and not reply.state & STATE_MOVING
            ):
                self._withhold_feedback = False
                return
            await asyncio.sleep(STILL_POLL_S)

    def _on_lost(self) -> None:
        was = self.connected
        self.connected = False
        self._writer = None
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(ConnectionError("controller link lost"))
        self._pending.clear()
        self._sent_at.clear()
        self._released.clear()
        if was and not self._closing:
            self.daemon.carry_out(self.daemon.core.link_lost(self.arm, self.daemon.now()))

    # ------------------------------------------------------------------- output
    def _new_id(self, kind: str) -> str:
        self._next_id += 1
        return f"{kind}-{self._next_id}"

    def _write(self, msg: m.RequestBase) -> None:
        """Write ``msg``; ``ConnectionError`` when the connection is gone or going (a
        controller that reset it: uvloop raises ``RuntimeError`` on such a write, asyncio
        drops it silently; both are the link lost, which the read side reports)."""
        w = self._writer
        if w is None or w.is_closing():
            raise ConnectionError("not connected")
        data = encode(msg)
        self._sent_at[str(msg.id)] = self.daemon.now()
        try:
            w.write(data)
        except RuntimeError as err:
            self._sent_at.pop(str(msg.id), None)
            raise ConnectionError(f"controller connection closed: {err}") from err

    async def request(self, req: m.RequestBase) -> m.Reply:
        """Send ``req`` and wait for its reply (``TimeoutError`` after REQUEST_TIMEOUT_S)."""
        fut: asyncio.Future[m.Reply] = asyncio.get_running_loop().create_future()
        self._pending[str(req.id)] = fut
        try:
            self._write(req)
        except ConnectionError:
            self._pending.pop(str(req.id), None)
            raise
        try:
            return await asyncio.wait_for(fut, REQUEST_TIMEOUT_S)
        finally:
            self._pending.pop(str(req.id), None)

    def send_command(self, cmd: ControllerCommand) -> None:
        """Send a released command; a send that cannot happen fails the command (fail closed)."""
        if not self.connected or self._writer is None:
            self._fail_later(cmd.id, "controller not connected")
            return
        req = command_to_request(cmd, cmd.id)
        self._released.add(cmd.id)
        fut: asyncio.Future[m.Reply] = asyncio.get_running_loop().create_future()
        self._pending[cmd.id] = fut
        fut.add_done_callback(self._command_reply(cmd.id))
        try:
            self._write(req)
        except ConnectionError:
            # the controller hung up under it: failed, as a command that found no link
            self._pending.pop(cmd.id, None)
            self._released.discard(cmd.id)
            self._fail_later(cmd.id, "controller not connected")

    def send_control(self, req: m.RequestBase) -> None:
        """Send a control request (``pause``, ``resume``, ``stop``, ``setMovementAuthority``)
        without waiting.  One that cannot be sent or is refused is logged; a refused or unsent
        authority or resume leaves the arm held or unauthorised, which fails closed, and a
        refused hold or stop is an error the planner's own stop guard cannot repair."""
        op = str(getattr(req, "op", type(req).__name__))
        if not self.connected or self._writer is None:
            log.warning("%s: %s not sent: controller not connected", self.arm, op)
            return
        fut: asyncio.Future[m.Reply] = asyncio.get_running_loop().create_future()
        key = str(req.id)
        self._pending[key] = fut

        def done(f: asyncio.Future[m.Reply]) -> None:
            self._pending.pop(key, None)
            if f.cancelled() or f.exception() is not None:
                return
            reply = f.result()
            if reply.rc != ReturnId.OK:
                level = logging.ERROR if op in ("pause", "stop") else logging.WARNING
                why = reply.error.reason if reply.error else reply.code
                log.log(level, "%s: controller refused %s: %s", self.arm, op, why)

        fut.add_done_callback(done)
        try:
            self._write(req)
        except ConnectionError:
            self._pending.pop(key, None)
            log.warning("%s: %s not sent: the controller connection is closing", self.arm, op)

    def new_request_id(self, kind: str) -> str:
        """A fresh id for a request the daemon sends on this link."""
        return self._new_id(kind)

    def _command_reply(self, cmd_id: str) -> Callable[[asyncio.Future[m.Reply]], None]:
        def done(fut: asyncio.Future[m.Reply]) -> None:
            self._pending.pop(cmd_id, None)
            if fut.cancelled() or fut.exception() is not None:
                return  # link loss is handled by _on_lost
            reply = fut.result()
            if reply.rc != ReturnId.OK:
                reason = reply.error.reason if reply.error else reply.code
                self._released.discard(cmd_id)
                d = self.daemon
                d.carry_out(
                    d.core.command_refused(self.arm, cmd_id, f"{reply.code}: {reason}", d.now())
                )

        return done

    def _planner_seq(self, seq: int) -> int:
        """The planner's number for report ``seq`` of this connection.

        A controller numbers its reports per connection, and one that restarted counts from 0
        again: taken as they are, its reports would be dropped as older than the last one seen
        (the arm would stay unknown, or go stale, until the count caught up).  The first report
        of each connection is numbered one past the last passed to the planner and the rest
        follow it, so duplicates and reordering within a connection are still caught.
        """
        if self._seq_offset is None:
            base = -1 if self._seq_planner is None else self._seq_planner
            self._seq_offset = base + 1 - seq
        return seq + self._seq_offset

    def _completion_seq(self, feedback_seq: int | None) -> int | None:
        """The planner's number for a completion's ``feedbackSeq`` (None when the report has
        none, or this connection has not numbered a report yet)."""
        if feedback_seq is None or self._seq_offset is None:
            return None
        return feedback_seq + self._seq_offset

    def _fail_later(self, cmd_id: str, reason: str) -> None:
        loop = asyncio.get_running_loop()
        d = self.daemon
        loop.call_soon(
            lambda: d.carry_out(d.core.command_refused(self.arm, cmd_id, reason, d.now()))
        )

    # -------------------------------------------------------------------- input
    async def _read(self, reader: asyncio.StreamReader) -> None:
        decoder = LineDecoder(max_line=self.daemon.config.network.max_line_bytes)
        while True:
            data = await reader.read(65536)
            if not data:
                raise ConnectionError("controller closed the connection")
            self.daemon.hold_timing.input("report")
            items = decoder.feed(data)
            # one batch per read: the core's outputs for every line of it are carried out
            # together (one write per client session; see ``carry_out``), except what goes to
            # a controller -- a release, a hold -- which goes out as soon as its line is
            # handled, not after the rest of the read (motion first)
            outputs: list[DaemonOutput] = []
            try:
                for item in items:
                    if isinstance(item, LineTooLong):
                        raise ConnectionError("controller sent an over-long line")
                    got = self._handle_line(item)
                    if any(isinstance(o, SendCommand | SendControl) for o in got):
                        self.daemon.carry_out(
                            [o for o in got if isinstance(o, SendCommand | SendControl)]
                        )
                        got = [o for o in got if not isinstance(o, SendCommand | SendControl)]
                    outputs += got
            finally:
                self.daemon.carry_out(outputs)

    def _handle_line(self, line: Any) -> list[DaemonOutput]:
        """The core's outputs for one line from the controller (carried out by the caller)."""
        msg = decode_controller_message(line)
        if isinstance(msg, ProtocolError):
            log.warning(
                "controller %s sent a bad message: %s (%s)", self.arm, msg.reason, msg.field
            )
            return []
        if isinstance(msg, m.Reply):
            key = str(msg.re)
            t_sent = self._sent_at.pop(key, None)
            out: list[DaemonOutput] = []
            if msg.t is not None and t_sent is not None:
                d = self.daemon
                self.round_trips += 1
                out = d.core.clock_round_trip(self.arm, t_sent, msg.t, d.now())
            fut = self._pending.get(key)
            if fut is not None and not fut.done():
                fut.set_result(msg)
            return out
        self.reports += 1
        d = self.daemon
        now = d.now()
        core = d.core
        match msg:
            case m.ReportFeedback():
                q = jointpos_to_q(msg.pos)
                self.q_latest = q
                self.seq_latest = msg.seq
                seq: int | None = self._planner_seq(msg.seq)
                if self._withhold_feedback:
                    seq = None
                else:
                    self._seq_planner = seq
                return core.feedback(self.arm, q, msg.seq, now, seq, t_controller=msg.t)
            case m.ReportDone():
                self._released.discard(str(msg.cmd))
                done_seq = self._completion_seq(msg.feedbackSeq)
                return core.motion_done(self.arm, str(msg.cmd), now, done_seq)
            case m.ReportFailed():
                self._released.discard(str(msg.cmd))
                reason = f"{msg.code}: {msg.reason}"
                fail_seq = self._completion_seq(msg.feedbackSeq)
                return core.motion_failed(self.arm, str(msg.cmd), reason, now, fail_seq)
            case _:
                return core.controller_report(self.arm, msg, now)
