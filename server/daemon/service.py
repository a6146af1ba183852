"""The planner daemon: the asyncio shell around the pure
:class:`~cospace.server.core.planner.Planner`.

One event loop owns everything: the listener for applications and observers, one
:class:`~cospace.server.daemon.session.ClientSession` per connection, one
:class:`~cospace.server.daemon.controller_link.ControllerLink` per arm, and a tick task.  Every call
into the planner passes ``now()`` (the loop's monotonic clock since start, times
``time_scale`` when the controllers run faster than real time, as ``cospace sim --speed``
does), and every returned action is carried out by :meth:`apply`: releases go to the arm's
controller link, events to the arm's application and to observers.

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
from collections import defaultdict
from typing import TYPE_CHECKING, Any

import numpy as np

from cospace.protocol import messages as m
from cospace.protocol.convert import event_to_wire, position_event
from cospace.protocol.framing import encode
from cospace.robots.cell import CellConfig
from cospace.server.core.cell_model import CellModel
from cospace.server.core.events import (
    Action,
    Authorize,
    Hold,
    Notify,
    PlannerEvent,
    Release,
    Resume,
    Stop,
)
from cospace.server.core.methods import make_method
from cospace.server.core.planner import Planner
from cospace.server.daemon.admission import Admission
from cospace.server.daemon.audit import AuditLog
from cospace.server.daemon.controller_link import ControllerLink
from cospace.server.daemon.health import LoopHealth, loop_health
from cospace.server.daemon.journal import CommandJournal
from cospace.server.daemon.recovery import DaemonState

if TYPE_CHECKING:
    from cospace.server.daemon.session import ClientSession

log = logging.getLogger("cospace.daemon")

POSITION_EVENT_EVERY = 5
"""Observers get every 5th feedback report as a ``position`` event (a reduced rate)."""
MIN_STALE_WALL_S = 0.25
"""The stale-feedback watchdog never fires on less than this much wall time (s), so that an
event-loop hiccup at a high ``time_scale`` is not mistaken for a lost controller."""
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
        self.status = DaemonState(self)
        """Starting / recovering / running / stopping, for operators (``getStatus``)."""
        self.cell = cell or CellModel(config)
        self.method_name = method or config.method
        self.planner = Planner(self.cell, make_method(self.method_name))
        self.planner.stale_after = max(
            config.timing.stale_feedback_s, MIN_STALE_WALL_S * time_scale
        )
        self.sessions: set[ClientSession] = set()
        self.admission = Admission(self)
        """Budgets of connections before and after hello (``server/daemon/admission.py``)."""
        self.owners: dict[str, ClientSession] = {}
        self.request_ids: dict[str, dict[str, m.RequestId]] = defaultdict(dict)
        """Per arm: planner command id -> the wire id the application used."""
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
        self._t0 = 0.0
        self.accepting = False
        self.stopped = asyncio.Event()
        self._fb_count: dict[str, int] = defaultdict(int)
        self.controller_faults: list[tuple[str, m.Message]] = []

    # ------------------------------------------------------------------- clock
    def now(self) -> float:
        """Planner time (s): loop time since start, times ``time_scale``."""
        return (asyncio.get_running_loop().time() - self._t0) * self.time_scale

    # --------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        """Listen, connect to the controllers, start ticking."""
        from cospace.server.daemon.session import ClientSession

        loop = asyncio.get_running_loop()
        self._t0 = loop.time()
        self.status.begin()  # reads the journal before anything is accepted
        net = self.config.network
        ssl_ctx: ssl.SSLContext | None = None
        if net.tls_cert and net.tls_key:
            ssl_ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
            ssl_ctx.load_cert_chain(net.tls_cert, net.tls_key)

        async def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            session = ClientSession(self, reader, writer)
            self.sessions.add(session)
            self.audit("session_open", session)
            try:
                if self.admission.admit(session):  # else told why and closed
                    await session.run()
            finally:
                self.sessions.discard(session)
                self.admission.left(session)
                self.session_closed(session)
                self.audit("session_closed", session)
                await session.finish()  # a lingering close drops the rest of its input

        self._server = await asyncio.start_server(
            on_client, self.host, self.port, ssl=ssl_ctx, limit=net.max_line_bytes + 2
        )
        sock = self._server.sockets[0]
        self.port = int(sock.getsockname()[1])
        self.accepting = True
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

    def log_health(self) -> LoopHealth:
        """Log (and return) the loop's task and session counts (SIGUSR1 of ``cospace serve``)."""
        health = loop_health(len(self.sessions))
        log.info("%s", health.line())
        return health

    async def _ticker(self) -> None:
        period = self.config.network.tick_period_s / self.time_scale
        while True:
            await asyncio.sleep(period)
            self.apply(self.planner.tick(self.now()))
            self.status.check()

    async def shutdown(self, drain_timeout: float = DRAIN_TIMEOUT_S) -> None:
        """Graceful shutdown in tiers (see module docstring)."""
        # tier 1: stop accepting
        self.accepting = False
        self.status.stopping()
        if self._server is not None:
            self._server.close()
        # tier 2: stop releasing; queued commands fail with a reason
        self.apply(self.planner.drain(self.now(), "shutting_down: the planner daemon is stopping"))
        # tier 3: let motions in flight finish
        loop = asyncio.get_running_loop()
        deadline = loop.time() + drain_timeout
        while any(r.state == "BUSY" for r in self.planner.arms) and loop.time() < deadline:
            if not any(link.connected for link in self.links.values()):
                break
            await asyncio.sleep(0.02)
        # tier 4: close
        for s in list(self.sessions):
            s.close_with(m.ClosingEvent, "shutting_down", "daemon stopping")
        if self._tick_task is not None:
            self._tick_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._tick_task
        for link in self.links.values():
            await link.close()
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
        self.journal.clean_stop()
        self.audit_log.close()
        self.stopped.set()
        log.info("cospace stopped")

    # ----------------------------------------------------------------- actions
    def apply(self, actions: list[Action]) -> None:
        """Carry out the planner's actions in order."""
        for act in actions:
            if isinstance(act, Release):
                if self.status.holding:
                    self.status.check()  # the last position just came in: say so first
                log.debug("release %s %s for %s", act.arm, act.command.id, act.for_cmd)
                self.journal.released(act.arm, act.for_cmd)
                self.audit("release", arm=act.arm, cmd=act.for_cmd, controller_cmd=act.command.id)
                self.links[act.arm].send_command(act.command)
            elif isinstance(act, Notify):
                self.publish(act.arm, act.event)
            elif isinstance(act, Authorize):
                link = self.links[act.arm]
                link.send_control(
                    m.SetMovementAuthority(
                        id=link.new_request_id("auth"),
                        cmdId=act.cmd_id,
                        limit=act.limit,
                        qLimit=act.q_limit,
                        ttl=max(act.expires - self.now(), 1e-3),
                    )
                )
            elif isinstance(act, Hold | Resume | Stop):
                link = self.links[act.arm]
                kind = type(act).__name__.lower()
                rid = link.new_request_id(kind)
                req: m.RequestBase
                if isinstance(act, Hold):
                    req, why = m.Pause(id=rid), act.why
                elif isinstance(act, Stop):
                    req, why = m.Stop(id=rid), act.why
                else:
                    req, why = m.Resume(id=rid), ""
                log.info("%s %s %s", kind, act.arm, why)
                self.audit(kind, arm=act.arm, reason=why)
                link.send_control(req)

    def publish(self, arm: str, event: PlannerEvent) -> None:
        """Send a planner event to ``arm``'s application and to observers."""
        wire = event_to_wire(event, arm, self.now(), self.request_ids[arm])
        kind = type(event).__name__
        if kind == "Fault":
            active = bool(getattr(event, "active", True))
            log.log(
                logging.WARNING if active else logging.INFO,
                "fault %s on %s: %s",
                "raised" if active else "cleared",
                arm,
                getattr(event, "reason", ""),
            )
            self.audit(
                "fault",
                arm=arm,
                code=getattr(event, "code", None),
                reason=getattr(event, "reason", ""),
                active=active,
                source="planner",
            )
        data = encode(wire)
        owner = self.owners.get(arm)
        if owner is not None:
            owner.send_bytes(data)
        for s in self.sessions:
            if s.role == "observer" and (s.arm is None or s.arm == arm):
                s.send_bytes(data)
        if kind in ("Done", "Failed", "Rejected"):
            cid = str(getattr(event, "cmd_id", ""))
            self.request_ids[arm].pop(cid, None)
            self.journal.ended(arm, cid, kind.lower())  # after the event went to the socket
        elif kind == "TaskDone":
            # a taskEnd marker ends without a Done of its own: forget the ids of every command
            # no longer in the arm's queue (finished markers), so the map does not grow
            queued = {c.id for c, _t in self.planner.arm(arm).queue}
            ids = self.request_ids[arm]
            for cid in [c for c in ids if c not in queued]:
                del ids[cid]
            for e in self.journal.open_of(arm):
                if e.op == "taskEnd" and e.cmd not in queued:
                    self.journal.ended(arm, e.cmd, "done")

    def position(self, arm: str, q: np.ndarray, seq: int | None) -> None:
        """A feedback report arrived: pass every Nth to observers as a ``position`` event."""
        self._fb_count[arm] += 1
        if self._fb_count[arm] % POSITION_EVENT_EVERY:
            return
        data = encode(position_event(arm, self.now(), q, seq))
        for s in self.sessions:
            if s.role == "observer" and (s.arm is None or s.arm == arm):
                s.send_bytes(data)

    def controller_report(self, arm: str, msg: m.Message) -> None:
        """A report the planner does not consume (e.g. a ground-truth fault): log and relay."""
        self.controller_faults.append((arm, msg))
        log.warning("controller %s reports %s", arm, msg.model_dump_json())
        if isinstance(msg, m.ReportFault):
            self.audit(
                "fault",
                arm=arm,
                code=msg.code,
                reason=msg.reason,
                active=msg.active,
                source="controller",
            )
        data = encode(msg)
        for s in self.sessions:
            if s.role == "observer" and (s.arm is None or s.arm == arm):
                s.send_bytes(data)

    def session_closed(self, session: ClientSession) -> None:
        """An application left: give up ownership and fail what it queued (nothing is freed)."""
        arm = session.arm
        if session.role == "application" and arm is not None and self.owners.get(arm) is session:
            del self.owners[arm]
            log.info("application for %s disconnected", arm)
            self.audit("ownership_released", session, reason="application disconnected")
            self.apply(
                self.planner.cancel_queued(
                    arm, self.now(), "application disconnected before release"
                )
            )

    def audit(self, kind: str, session: ClientSession | None = None, **fields: Any) -> None:
        """Append an audit record (:mod:`cospace.server.daemon.audit`) about ``session`` (its
        serial, peer, role and arm, unless ``fields`` name them)."""
        if not self.audit_log.enabled:
            return
        rec: dict[str, Any] = {}
        if session is not None:
            rec = {
                "session": session.serial,
                "peer": session.peer,
                "role": session.role,
                "arm": session.arm,
            }
        rec.update(fields)
        self.audit_log.record(kind, t=self.now(), **rec)
