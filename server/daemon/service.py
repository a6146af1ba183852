"""The planner daemon's asyncio shell around the sans-I/O
:class:`~cospace.server.daemon.daemon_core.DaemonCore` (which wraps the pure
:class:`~cospace.server.core.planner.Planner`).

One event loop owns everything: the listener for applications and observers, one
:class:`~cospace.server.daemon.session.ClientConnection` per connection, one
:class:`~cospace.server.daemon.controller_link.ControllerLink` per arm, and a tick task.  Every
call into the core passes ``now()`` (the loop's monotonic clock since start, times
``time_scale`` when the controllers run faster than real time, as ``cospace sim --speed``
does), and every output it returns is carried out by :meth:`PlannerDaemon.carry_out`: bytes to
a client's socket, released commands and control requests to the arm's controller link,
forwarded requests as relay tasks, audit records to the audit file.

Shutdown in tiers (SIGTERM/SIGINT): stop accepting connections, stop releasing (queued commands
fail with ``shutting_down``), let motions in flight finish (with a timeout), close sessions and
links.

Crash safety: with a command journal (:mod:`cospace.server.daemon.journal`) every accepted command
is on disk before its ``OK``; a daemon restarted after being killed reports, through
:mod:`cospace.server.daemon.recovery`, every command that had not ended as failed
(``daemon_restarted``) and releases nothing until every arm's position is read back.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import ssl
import time
from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np

from cospace.protocol import messages as m
from cospace.protocol.planner_events import PlannerEvent
from cospace.robots.cell import CellConfig
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import make_method
from cospace.server.core.planner import Planner
from cospace.server.daemon.admission import Admission
from cospace.server.daemon.audit import AuditLog
from cospace.server.daemon.controller_link import ControllerLink
from cospace.server.daemon.daemon_core import DaemonCore
from cospace.server.daemon.health import LoopHealth, loop_health
from cospace.server.daemon.hold_timing import HoldTiming
from cospace.server.daemon.journal import CommandJournal
from cospace.server.daemon.observer_queue import ObserverQueue
from cospace.server.daemon.outputs import (
    Audit,
    CloseClient,
    DaemonOutput,
    Forward,
    JournalEnded,
    JournalTold,
    SendCommand,
    SendControl,
    SendTo,
)
from cospace.server.daemon.recovery import DaemonState
from cospace.server.daemon.session import ClientConnection

if TYPE_CHECKING:
    from cospace.server.daemon.metrics import DaemonMetrics

log = logging.getLogger("cospace.daemon")

DRAIN_TIMEOUT_S = 60.0
"""Tier 3 of shutdown: how long (wall s) motions in flight may take to finish."""


class ConfigurationError(ValueError):
    """The daemon cannot start with this configuration (e.g. non-loopback without TLS)."""


def is_loopback(host: str) -> bool:
    """True for loopback addresses and ``localhost``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_endpoint(text: str) -> tuple[str, int]:
    """``host:port`` -> (host, port)."""
    host, _, port = text.rpartition(":")
    return host or "127.0.0.1", int(port)


TIMER_SLACK_S = 0.001
"""How much earlier than due the ticker's sleep ends (s): the resolution of uvloop's (libuv's)
timers, which round a delay up to whole milliseconds."""


class PlannerDaemon:
    """The planner as a network service (see module docstring).

    Args:
        config: the cell.
        method: release policy name (default: the cell file's).
        host / port: where applications connect (default: the cell file's ``[network]``;
            port 0 picks a free one, see :attr:`port` after :meth:`start`).
        controllers: per arm ``(host, port)`` of its controller (default: cell file).
        time_scale: planner seconds per wall second (match ``cospace sim --speed``).
        audit_log: file of the audit log (default: the cell file's ``network.audit_log``;
            see :mod:`cospace.server.daemon.audit`).
        journal: file of the command journal (default: the cell file's ``network.journal``;
            see :mod:`cospace.server.daemon.journal`).
        metrics: ``host:port`` of the Prometheus endpoint (default: the cell file's
            ``network.metrics``; port 0 picks a free one, see :attr:`metrics_port`; needs the
            ``prometheus-client`` package, see :mod:`cospace.server.daemon.metrics`).
    """

    def __init__(
        self,
        config: CellConfig,
        *,
        method: str | None = None,
        host: str | None = None,
        port: int | None = None,
        controllers: dict[str, tuple[str, int]] | None = None,
        time_scale: float = 1.0,
        cell: CellModel | None = None,
        audit_log: str | None = None,
        journal: str | None = None,
        metrics: str | None = None,
    ) -> None:
        net = config.network
        self.config = config
        self.host = host if host is not None else net.listen_host
        self.port = port if port is not None else net.listen_port
        if not is_loopback(self.host) and not (net.tls_cert and net.tls_key and net.credentials):
            raise ConfigurationError(
                f"network.listen_host {self.host!r} is not loopback: configure tls_cert, tls_key "
                "and credentials to listen on it"
            )
        self.time_scale = time_scale
        self.audit_log = AuditLog(audit_log if audit_log is not None else net.audit_log)
        self.journal = CommandJournal(journal if journal is not None else net.journal)
        self.cell = cell or CellModel(config)
        self.method_name = method or config.method
        self.planner = Planner(self.cell, make_method(self.method_name))
        self.core = DaemonCore(
            config,
            self.planner,
            self.cell,
            self.journal,
            time_scale=time_scale,
            audit_enabled=self.audit_log.enabled,
        )
        self.metrics: DaemonMetrics | None = None
        """Prometheus metrics, when ``network.metrics`` (or ``metrics=``) names an address."""
        self.metrics_port: int | None = None
        """The port ``/metrics`` is served on, after :meth:`start`."""
        metrics_at = metrics if metrics is not None else net.metrics
        self._metrics_at = None if metrics_at is None else parse_endpoint(metrics_at)
        if self._metrics_at is not None:
            from cospace.server.daemon.metrics import DaemonMetrics

            self.metrics = DaemonMetrics(self.core)
        self.connections: dict[int, ClientConnection] = {}
        """Open client connections by session number."""
        self.hold_timing = HoldTiming()
        """The daemon's share of a hold, measured (input handled → ``pause`` written)."""
        self.core.urgent = self.send_now
        self.observer_lines = ObserverQueue()
        """Observers' lines, handed to the core a bounded slice per loop turn (motion first)."""
        self.lingering = 0
        """Closed connections still dropping their client's input (see
        :meth:`ClientConnection.finish`)."""
        self.links: dict[str, ControllerLink] = {}
        for a in config.arms:
            if controllers is not None and a.name in controllers:
                h, p = controllers[a.name]
            elif a.controller is not None:
                h, p = parse_endpoint(a.controller)
            else:
                raise ConfigurationError(f"arms: {a.name!r} has no controller endpoint")
            self.links[a.name] = ControllerLink(self, a.name, h, p)
        self._server: asyncio.Server | None = None
        self._tick_task: asyncio.Task[None] | None = None
        self._relays: set[asyncio.Task[None]] = set()
        """Forwarded requests waiting for the controller's reply."""
        self._t0 = 0.0
        self.stopped = asyncio.Event()

    # ------------------------------------------------------- the core's state
    @property
    def status(self) -> DaemonState:
        """Starting / recovering / running / stopping, for operators (``getStatus``)."""
        return self.core.status

    @property
    def admission(self) -> Admission:
        """Budgets of connections before and after hello."""
        return self.core.admission

    @property
    def accepting(self) -> bool:
        """True while new connections and commands are accepted."""
        return self.core.accepting

    @property
    def owners(self) -> dict[str, int]:
        """Arm -> session number of the application that owns it."""
        return self.core.owners

    @property
    def request_ids(self) -> dict[str, dict[str, m.RequestId]]:
        """Per arm: planner command id -> the wire id the application used."""
        return self.core.request_ids

    @property
    def controller_faults(self) -> list[tuple[str, m.Message]]:
        """Controller reports the planner does not consume, as received."""
        return self.core.controller_faults

    # ------------------------------------------------------------------- clock
    def now(self) -> float:
        """Planner time (s): monotonic time since start, times ``time_scale``.  Read fresh (not
        the loop's cached time, which uvloop keeps at millisecond steps of a coarse clock): the
        controller round trips measured with it bound the clock offset, and a coarse time would
        make a bound that a steady clock contradicts."""
        return (time.monotonic() - self._t0) * self.time_scale

    # --------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        """Listen, connect to the controllers, start ticking."""
        loop = asyncio.get_running_loop()
        self._t0 = time.monotonic()
        self.carry_out(self.core.start(self.now()))  # reads the journal before anything else
        net = self.config.network
        ssl_ctx: ssl.SSLContext | None = None
        if net.tls_cert and net.tls_key:
            ssl_ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
            ssl_ctx.load_cert_chain(net.tls_cert, net.tls_key)
        self._server = await asyncio.start_server(
            self._on_client, self.host, self.port, ssl=ssl_ctx, limit=net.max_line_bytes + 2
        )
        sock = self._server.sockets[0]
        self.port = int(sock.getsockname()[1])
        if self.metrics is not None and self._metrics_at is not None:
            self.metrics_port = self.metrics.serve(*self._metrics_at)
            log.info("metrics on http://%s:%d/metrics", self._metrics_at[0], self.metrics_port)
        for link in self.links.values():
            link.start()
        self._tick_task = loop.create_task(self._ticker(), name="planner-tick")
        log.info(
            "cospace serving cell %r with method %s on %s:%d",
            self.config.name,
            self.method_name,
            self.host,
            self.port,
        )

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = str(writer.get_extra_info("peername"))
        number, outputs = self.core.connect(peer, self.now())
        conn = ClientConnection(self, number, reader, writer)
        self.connections[number] = conn
        try:
            self.carry_out(outputs)
            if self.core.is_open(number):  # else told why and closed
                await conn.run()
        finally:
            del self.connections[number]
            self.carry_out(self.core.disconnect(number, self.now()))
            await conn.finish()  # a lingering close drops the rest of its input

    def log_health(self) -> LoopHealth:
        """Log (and return) the loop's task and session counts (SIGUSR1 of ``cospace serve``)."""
        health = loop_health(len(self.connections))
        log.info("%s", health.line())
        return health

    async def _ticker(self) -> None:
        """Tick the core every ``network.tick_period_s`` of planner time, at a fixed rate: the
        next tick is due one period after the last was due, not after the last one's work (the
        guarded method's envelope counts on the next tick within a period); a tick later than
        a whole period is not made up for, the next is due a period after it.  The sleep ends
        :data:`TIMER_SLACK_S` early: uvloop's timers round up to whole milliseconds, and a tick
        a little early only guards more often."""
        period = self.config.network.tick_period_s / self.time_scale
        slack = min(TIMER_SLACK_S, period / 2.0)  # a fast time scale: at most half a period
        loop = asyncio.get_running_loop()
        due = loop.time() + period
        while True:
            await asyncio.sleep(max(0.0, due - loop.time() - slack))
            now = loop.time()
            due = due + period if now < due + period else now + period
            self.hold_timing.tick()
            self.carry_out(self.core.tick(self.now()))
            if self.metrics is not None:
                self.metrics.refresh()

    async def shutdown(self, drain_timeout: float = DRAIN_TIMEOUT_S) -> None:
        """Graceful shutdown in tiers (see module docstring)."""
        # tier 1: stop accepting
        self.carry_out(self.core.stop_accepting(self.now()))
        if self._server is not None:
            self._server.close()
        # tier 2: stop releasing; queued commands fail with a reason
        reason = "shutting_down: the planner daemon is stopping"
        self.carry_out(self.core.drain(self.now(), reason))
        # tier 3: let motions in flight finish
        loop = asyncio.get_running_loop()
        deadline = loop.time() + drain_timeout
        while self.core.busy() and loop.time() < deadline:
            if not any(link.connected for link in self.links.values()):
                break
            await asyncio.sleep(0.02)
        # tier 4: close
        self.carry_out(self.core.close_all(self.now(), "shutting_down", "daemon stopping"))
        await self.observer_lines.close()
        if self._tick_task is not None:
            self._tick_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._tick_task
        for link in self.links.values():
            await link.close()
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
        if self.metrics is not None:
            self.metrics.refresh()
            self.metrics.close()
        self.journal.clean_stop()
        self.audit_log.close()
        self.stopped.set()
        log.info("cospace stopped")

    # ----------------------------------------------------------------- outputs
    def send_now(self, out: SendCommand | SendControl) -> None:
        """Write a release or a control to its controller's link (the core's
        :attr:`~cospace.server.daemon.daemon_core.DaemonCore.urgent`: called the moment the
        core decides it, before the events of the same call are encoded)."""
        if isinstance(out, SendCommand):
            self.links[out.arm].send_command(out.command)
            self.hold_timing.released(out.arm)
            return
        self.links[out.arm].send_control(out.request)
        if isinstance(out.request, m.Pause):
            self.hold_timing.pause_written(out.arm)

    def carry_out(self, outputs: Iterable[DaemonOutput]) -> None:
        """Do what the core returned: motion first, then the rest in order.

        - Commands and controls for the controllers (:class:`SendCommand`,
          :class:`SendControl`) go out before anything else of the batch, so a release or a
          hold never waits behind the replies and events to clients that the same call made
          (the journal's release record was written during the call, before this).
        - The bytes for one client session are joined and written once (one system call, not
          one per message), in the order the core gave them; they are written before a
          :class:`CloseClient` and before any journal record that says they were sent.
        """
        outs = list(outputs)
        for out in outs:
            if isinstance(out, SendCommand | SendControl):
                self.send_now(out)
        pending: dict[int, list[bytes]] = {}

        def flush() -> None:
            for session, chunks in pending.items():
                conn = self.connections.get(session)
                if conn is not None:
                    conn.send_bytes(chunks[0] if len(chunks) == 1 else b"".join(chunks))
            pending.clear()

        for out in outs:
            match out:
                case SendTo():
                    pending.setdefault(out.session, []).append(out.data)
                case CloseClient():
                    flush()
                    conn = self.connections.get(out.session)
                    if conn is not None:
                        conn.close(linger=out.linger)
                case SendCommand() | SendControl():
                    pass
                case Forward():
                    self._relay(out)
                case Audit():
                    self.audit_log.record(out.kind, t=out.t, **out.fields)
                case JournalEnded():
                    flush()
                    self.journal.ended(out.arm, out.cmd, out.outcome)
                case JournalTold():
                    flush()
                    self.journal.told(out.entry)
        flush()

    def _relay(self, fwd: Forward) -> None:
        link = self.links[fwd.arm]

        async def relay() -> None:
            try:
                reply = await link.request(fwd.request)
            except (TimeoutError, ConnectionError) as err:
                why = str(err) or "timeout"
                self.carry_out(
                    self.core.forward_reply(fwd.session, fwd.wire_id, None, why, self.now())
                )
                return
            self.carry_out(self.core.forward_reply(fwd.session, fwd.wire_id, reply, "", self.now()))

        # keep a reference: the loop holds tasks only weakly, a collected one never replies
        task = asyncio.get_running_loop().create_task(relay(), name=f"relay-{fwd.session}")
        self._relays.add(task)
        task.add_done_callback(self._relays.discard)

    # ------------------------------------------- entry points kept for the tests
    def publish(self, arm: str, event: PlannerEvent) -> None:
        """Send a planner event to ``arm``'s application and to observers."""
        self.carry_out(self.core.planner_event(arm, event, self.now()))

    def position(self, arm: str, q: np.ndarray, seq: int | None) -> None:
        """A feedback report arrived that the planner does not take (observers only)."""
        self.carry_out(self.core.feedback(arm, q, seq, self.now(), None))
