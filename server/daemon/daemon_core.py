"""The planner daemon as a sans-I/O state machine: sessions, roles, credentials, ownership,
budgets, id mapping, the planner calls, routing of events and the audit trail — with no socket,
no task and no clock of its own.

The asyncio shell (:mod:`cospace.server.daemon.service`, :mod:`~cospace.server.daemon.session`,
:mod:`~cospace.server.daemon.controller_link`) reads bytes and reports, calls one method here
with the planner time ``now`` (s), and carries out the :data:`~cospace.server.daemon.outputs.
DaemonOutput` list it gets back, in order.  So every rule of a session can be tested in memory
(``tests/server/daemon/``), and the daemon behaves the same whatever drives it.

Inputs:

- clients: :meth:`DaemonCore.connect`, :meth:`DaemonCore.receive_line`,
  :meth:`DaemonCore.disconnect`, :meth:`DaemonCore.forward_reply`;
- controllers (one link per arm): :meth:`DaemonCore.link_up`, :meth:`DaemonCore.link_lost`,
  :meth:`DaemonCore.feedback`, :meth:`DaemonCore.motion_done`,
  :meth:`DaemonCore.motion_failed`, :meth:`DaemonCore.command_refused`,
  :meth:`DaemonCore.controller_report`;
- time and lifecycle: :meth:`DaemonCore.start`, :meth:`DaemonCore.tick`,
  :meth:`DaemonCore.stop_accepting`, :meth:`DaemonCore.drain`, :meth:`DaemonCore.close_all`.

One journal record is not an output: an accepted command is written *during* the call
(:class:`JournalPort`), because it must be on disk (fsync'd) before its ``OK`` is decided — a
journal that cannot write refuses the command, which an output carried out later could not do
(a release is recorded during the call too, before the command goes out).  The records that
must follow what they record — a command ended, a recovered command told — are outputs after
the bytes they record.  Log lines go to :mod:`logging` as everywhere.

Time: ``now`` is planner time (s since start, times ``time_scale``); budgets in wall seconds
(rate limits, ``hello`` deadlines, log throttling) use ``now / time_scale``.
"""

from __future__ import annotations

import itertools
import json
import logging
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from cospace.protocol import messages as m
from cospace.protocol.codes import (
    CODE_BY_NAME,
    STATE_BUFFER_FULL,
    STATE_MOVING,
    STATE_RECOVERING,
    STATE_SERVO_ON,
    ReturnId,
)
from cospace.protocol.commands import PtpMove
from cospace.protocol.convert import (
    COMMAND_OPS,
    X_to_carpos,
    event_to_wire,
    planner_cmd_id,
    position_event,
    q_to_jointpos,
    reply_for_rejection,
    to_command,
)
from cospace.protocol.errors import ProtocolError
from cospace.protocol.framing import decode_request, encode
from cospace.protocol.planner_events import (
    Accepted,
    AuthorityGiven,
    Done,
    Failed,
    Fault,
    Held,
    PlannerEvent,
    Rejected,
    TaskDone,
)
from cospace.robots.cell import CellConfig
from cospace.server.core.actions import Action, Authorize, Hold, Notify, Release, Resume, Stop
from cospace.server.core.cell_model import CellModel
from cospace.server.core.planner import MAX_QUEUE, Planner
from cospace.server.daemon.admission import Admission
from cospace.server.daemon.journal import Entry, JournalError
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
from cospace.server.daemon.reservation_feed import ReservationFeed
from cospace.server.daemon.session_rules import (
    FORWARDED_OWNER,
    FORWARDED_READ,
    SERVER_NAME,
    SessionState,
    credential_refusal,
    not_implemented_reason,
    op_of,
    peek_id,
    quick_refusal,
    renamed,
    same_secret,
    target_field,
)

FloatArray = npt.NDArray[np.float64]

log = logging.getLogger("cospace.daemon")
session_log = logging.getLogger("cospace.session")

PAUSED_ORPHAN = (
    "paused by its application, which disconnected: the motion stays paused until the arm's "
    "next application sends resume (or stop)"
)
"""The ``held`` reason for an arm left paused (docs/design.md, "An application that pauses and
leaves")."""
POSITION_EVENT_EVERY = 5
"""Observers get every 5th feedback report as a ``position`` event (a reduced rate)."""
MIN_STALE_WALL_S = 0.25
"""The stale-feedback watchdog never fires on less than this much wall time (s), so that an
event-loop hiccup at a high ``time_scale`` is not mistaken for a lost controller."""


class JournalPort(Protocol):
    """The command journal as the core uses it (:class:`~cospace.server.daemon.journal.
    CommandJournal`, or an in-memory one in tests)."""

    @property
    def boot(self) -> str: ...

    @property
    def enabled(self) -> bool: ...

    @property
    def previous_clean(self) -> bool: ...

    def open(self) -> list[Entry]: ...

    def accepted(self, entry: Entry) -> None:
        """Persist an accepted command (raise :class:`JournalError` if it cannot)."""
        ...

    def released(self, arm: str, cmd: str) -> None: ...

    def ended(self, arm: str, cmd: str, outcome: str) -> None: ...

    def open_of(self, arm: str) -> list[Entry]: ...

    def told(self, entry: Entry) -> None: ...


class DaemonCore:
    """The daemon's decisions (see module docstring).

    Args:
        config: the cell.
        planner: the pure planner (built on ``cell``).
        cell: the planner's cell model.
        journal: the command journal.
        time_scale: planner seconds per wall second.
        audit_enabled: whether :class:`~cospace.server.daemon.outputs.Audit` records are
            produced at all (an audit log is configured).
        epoch: wall-clock time since the epoch (s), for the journal's ``ts`` (for people).
    """

    def __init__(
        self,
        config: CellConfig,
        planner: Planner,
        cell: CellModel,
        journal: JournalPort,
        *,
        time_scale: float = 1.0,
        audit_enabled: bool = False,
        epoch: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.planner = planner
        self.cell = cell
        self.journal = journal
        self.time_scale = time_scale
        self.audit_enabled = audit_enabled
        self._epoch = epoch
        self.planner.stale_after = max(
            config.timing.stale_feedback_s, MIN_STALE_WALL_S * time_scale
        )
        self.arm_names = tuple(a.name for a in config.arms)
        self.sessions: dict[int, SessionState] = {}
        """Open client sessions by number, before and after ``hello``."""
        self.owners: dict[str, int] = {}
        """Arm -> the number of the application session that owns it."""
        self.request_ids: dict[str, dict[str, m.RequestId]] = defaultdict(dict)
        """Per arm: planner command id -> the wire id the application used."""
        self.connected: dict[str, bool] = {a: False for a in self.arm_names}
        """Arm -> whether its controller link is up (hello answered)."""
        self.servo_off: dict[str, bool] = {a: False for a in self.arm_names}
        """Arm -> its controller answered OK to the last ``servoOFF`` forwarded to it (and no
        ``servoON`` since): ``getState`` then says the servo is off.  Kept across a link drop,
        as the controller keeps its servo state."""
        self._forwarded: dict[tuple[int, m.RequestId], tuple[str, str]] = {}
        """(session, wire id) -> (arm, op) of a request forwarded to a controller."""
        self.q_latest: dict[str, FloatArray | None] = {a: None for a in self.arm_names}
        """Arm -> the last joint position (rad) its controller reported, withheld or not."""
        self.controller_faults: list[tuple[str, m.Message]] = []
        self.accepting = False
        self.admission = Admission(self)
        """Budgets of connections before and after hello (``server/daemon/admission.py``)."""
        self.status = DaemonState(self)
        """Starting / recovering / running / stopping, for operators (``getStatus``)."""
        self.tally: Counter[tuple[str, str, str]] = Counter()
        """Counts for metrics, by (what, arm, label): ``commands`` by outcome (``done``,
        ``failed``, ``rejected``; application commands only), ``faults`` by code, ``holds``."""
        self.release_waits: list[tuple[str, float]] = []
        """(arm, s from submission to release) of application commands released since the
        shell last took them (:meth:`take_release_waits`)."""
        self._serials = itertools.count(1)
        self._control_ids = itertools.count(1)
        self._fb_count: dict[str, int] = defaultdict(int)
        self._out: list[DaemonOutput] = []
        self.urgent: Callable[[SendCommand | SendControl], None] | None = None
        """Where releases and controls for the controllers go the moment they are decided
        (the shell's socket writes), before the rest of the same call -- its events for
        clients, its other actions -- is turned into bytes; None (pure use, tests): they are
        returned with the other outputs, in the same order."""
        self._now = 0.0
        self.reservation_feed = ReservationFeed(self.arm_names, config.network.max_line_bytes)
        """The numbered ``reservations`` events of observers (``reservation_feed.py``)."""

    # ------------------------------------------------------------------ outputs
    def _take(self) -> list[DaemonOutput]:
        self._tell_reservations()
        out, self._out = self._out, []
        return out

    def _tell_reservations(self) -> None:
        """Observers of an arm whose reservation changed during this call get its changes."""
        feed = self.reservation_feed
        for arm in self.arm_names:
            if not feed.stale(self.planner.table, arm):
                continue
            observers = self.observers_of(arm)
            if not observers:
                continue  # nobody to tell: the next observer gets a snapshot
            for ev in feed.changes(self.planner.table, arm):
                data = encode(event_to_wire(ev, arm, self._now))
                for s in observers:
                    self.send(s, data)

    def _reservation_snapshot(self, session: SessionState) -> None:
        """A new observer's picture of what the arms it follows hold (to every observer of
        those arms, as numbered events: see ``reservation_feed.py``)."""
        for arm in self.arm_names:
            if not session.follows(arm):
                continue
            observers = self.observers_of(arm)
            for ev in self.reservation_feed.snapshot(self.planner.table, arm):
                data = encode(event_to_wire(ev, arm, self._now))
                for s in observers:
                    self.send(s, data)

    def now(self) -> float:
        """The planner time (s) of the call being answered."""
        return self._now

    def wall(self) -> float:
        """Wall seconds since start at the call being answered (budgets, deadlines)."""
        return self._now / self.time_scale

    def send(self, session: SessionState, data: bytes) -> None:
        """``data`` to ``session`` unless the core closed it."""
        if not session.closed:
            self._out.append(SendTo(session.serial, data))

    def record_told(self, entry: Entry) -> None:
        """Journal recovered command ``entry`` as reported, after what was sent so far."""
        self._out.append(JournalTold(entry))

    def send_message(self, session: SessionState, msg: m.Message) -> None:
        """One message to ``session``."""
        self.send(session, encode(msg))

    def audit(self, kind: str, session: SessionState | None = None, **fields: Any) -> None:
        """An audit record (:mod:`cospace.server.daemon.audit`) about ``session`` (its serial,
        peer, role and arm, unless ``fields`` name them)."""
        if not self.audit_enabled:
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
        self._out.append(Audit(kind, self._now, rec))

    def close_with(
        self, session: SessionState, code: str, reason: str, *, linger: bool = False
    ) -> None:
        """Tell ``session`` why (a ``closing`` event with ``code``), then close it."""
        if session.closed:
            return
        rc = CODE_BY_NAME[code]
        # about the session: a session without an arm (an observer of every arm, or one that
        # has not said hello) gets it without one, not under an arm it has nothing to do with
        ev = m.ClosingEvent(arm=session.arm, t=max(self._now, 0.0), rc=rc, code=code, reason=reason)
        self.send_message(session, ev)
        session.closed = True
        self._out.append(CloseClient(session.serial, linger=linger))

    def observers_of(self, arm: str) -> list[SessionState]:
        """Open sessions that get ``arm``'s events as observers."""
        return [s for s in self.sessions.values() if s.follows(arm)]

    # ---------------------------------------------------------------- lifecycle
    def start(self, now: float) -> list[DaemonOutput]:
        """Read the journal (recovery or not) and start accepting connections."""
        self._now = now
        self.status.begin()
        self.accepting = True
        return self._take()

    def tick(self, now: float) -> list[DaemonOutput]:
        """Periodic: the planner's watchdogs and retries, recovery progress, hello deadlines."""
        self._now = now
        self.apply(self.planner.tick(now))
        self.status.check()
        self.admission.check_deadlines(self.wall())
        return self._take()

    def stop_accepting(self, now: float) -> list[DaemonOutput]:
        """Shutdown tier 1: no new connection or command is accepted."""
        self._now = now
        self.accepting = False
        self.status.stopping()
        return self._take()

    def drain(self, now: float, reason: str) -> list[DaemonOutput]:
        """Shutdown tier 2: nothing more is released; queued commands fail with ``reason``."""
        self._now = now
        self.apply(self.planner.drain(now, reason))
        return self._take()

    def busy(self) -> bool:
        """True while some arm's motion is in flight (shutdown tier 3 waits for it)."""
        return any(r.state == "BUSY" for r in self.planner.arms)

    def close_all(self, now: float, code: str, reason: str) -> list[DaemonOutput]:
        """Shutdown tier 4: tell every session why and close it."""
        self._now = now
        for s in list(self.sessions.values()):
            self.close_with(s, code, reason)
        return self._take()

    # ------------------------------------------------------------------ clients
    def connect(self, peer: str, now: float) -> tuple[int, list[DaemonOutput]]:
        """A client connected from ``peer``: its session number, and what to do (a refused
        connection is told why and closed: see :meth:`is_open`)."""
        self._now = now
        net = self.config.network
        s = SessionState(
            serial=next(self._serials),
            peer=peer,
            rate=float(net.max_requests_per_s),
            tokens=float(net.max_requests_per_s),
            t_tokens=self.wall(),
        )
        self.sessions[s.serial] = s
        self.audit("session_open", s)
        self.admission.admit(s, self.wall())
        return s.serial, self._take()

    def is_open(self, session: int) -> bool:
        """True while the core has not closed ``session``."""
        s = self.sessions.get(session)
        return s is not None and not s.closed

    def session(self, session: int) -> SessionState | None:
        """The state of session ``session``, if it is open."""
        return self.sessions.get(session)

    def disconnect(self, session: int, now: float) -> list[DaemonOutput]:
        """Session ``session``'s connection ended: give up its ownership and fail what its
        application queued (nothing is freed: motions released go on)."""
        self._now = now
        s = self.sessions.pop(session, None)
        if s is None:
            return self._take()
        s.closed = True
        self.admission.left(s)
        arm = s.arm
        if s.role == "application" and arm is not None and self.owners.get(arm) == s.serial:
            del self.owners[arm]
            log.info("application for %s disconnected", arm)
            self.audit("ownership_released", s, reason="application disconnected")
            self.apply(
                self.planner.cancel_queued(arm, now, "application disconnected before release")
            )
            if self.planner.arm(arm).paused:
                # held, not resumed: moving the arm again is its next owner's decision
                log.warning("%s left paused by its application, which disconnected", arm)
                self.audit("left_paused", s, arm=arm)
                self.apply(self.planner.app_paused(arm, True, now, PAUSED_ORPHAN))
        self.audit("session_closed", s)
        return self._take()

    def slow_reader(self, session: int, now: float) -> list[DaemonOutput]:
        """The shell dropped ``session`` for not reading its events (its buffer passed the
        bound); counted in the log, throttled."""
        self._now = now
        s = self.sessions.get(session)
        if s is not None:
            s.closed = True
            self.admission.throttle.warning(
                "not_reading",
                "session %d (%s) not reading: disconnected",
                s.serial,
                s.peer,
                now=self.wall(),
            )
        return self._take()

    def receive_line(self, session: int, line: bytes, now: float) -> list[DaemonOutput]:
        """One request line (without its newline) from ``session``."""
        self._now = now
        s = self.sessions.get(session)
        if s is None or s.closed:
            return self._take()
        self._line(s, line)
        return self._take()

    def line_too_long(
        self, session: int, reply: m.Reply, reason: str, now: float
    ) -> list[DaemonOutput]:
        """``session`` sent a line over the limit: the error, then close (lingering)."""
        self._now = now
        s = self.sessions.get(session)
        if s is not None and not s.closed:
            self.send_message(s, reply)
            self.close_with(s, "line_too_long", reason, linger=True)
        return self._take()

    def forward_reply(
        self, session: int, wire_id: m.RequestId, reply: m.Reply | None, error: str, now: float
    ) -> list[DaemonOutput]:
        """The controller answered a request forwarded for ``session`` (``reply``), or it could
        not (``reply`` None, ``error`` says why): answer the client under its own id."""
        self._now = now
        arm, op = self._forwarded.pop((session, wire_id), ("", ""))
        if reply is not None and reply.rc == ReturnId.OK and op in ("servoON", "servoOFF"):
            self.servo_off[arm] = op == "servoOFF"
        s = self.sessions.get(session)
        if s is None:
            return self._take()
        if reply is None:
            self.send_message(
                s, m.Reply.fail(wire_id, ReturnId.NOT_CONNECTED, f"controller: {error}")
            )
        else:
            # the controller's clock stamp is the planner's business, not the application's
            self.send_message(s, reply.model_copy(update={"re": wire_id, "t": None}))
        return self._take()

    def _line(self, s: SessionState, line: bytes) -> None:
        if s.role is None and not self._before_hello(s, line):
            return
        if s.role is not None and not s.take_token(self.wall()):
            # refused before any validation: a flood past the rate costs a JSON parse per line
            reason = "too many requests; retry later"
            self.send(s, quick_refusal(peek_id(line), ReturnId.RATE_LIMITED, reason))
            return
        req = decode_request(line, self.config.network.max_line_bytes)
        if isinstance(req, ProtocolError):
            self.send_message(s, req.reply())
            return
        if s.role is None and not s.take_token(self.wall()):
            self.send_message(
                s, m.Reply.fail(req.id, ReturnId.RATE_LIMITED, "too many requests; retry later")
            )
            return
        try:
            self._handle(s, req)
        except Exception:  # never let one request take the daemon down
            session_log.exception(
                "error handling %s from session %d", getattr(req, "op", "?"), s.serial
            )
            self.send_message(
                s, m.Reply.fail(req.id, ReturnId.NG, "internal error handling the request")
            )

    def _before_hello(self, s: SessionState, line: bytes) -> bool:
        """A line before hello: True to handle it in full (a ``hello``, or a line that is not
        a JSON object, which gets its typed error); otherwise it is refused here, cheaply, and
        counted against ``network.max_pre_hello_requests`` (past it the connection closes)."""
        s.pre_hello += 1
        if s.pre_hello > self.config.network.max_pre_hello_requests:
            self.admission.too_many_requests(s)
            return False
        try:
            obj = json.loads(line)
        except (ValueError, RecursionError):
            return True
        if not isinstance(obj, dict) or obj.get("op") == "hello":
            return True
        hint = "say hello first"
        self.send(s, quick_refusal(obj.get("id"), ReturnId.UNAUTHORIZED, hint, "op"))
        return False

    # ----------------------------------------------------------------- verdicts
    def _reject(self, s: SessionState, req: m.RequestBase, reply: m.Reply) -> None:
        """Send a refusal of a request that never reached the planner, and audit it."""
        self.send_message(s, reply)
        self._audit_reply(s, "rejection", req, reply)

    def _hello_refused(self, s: SessionState, req: m.Hello, reply: m.Reply) -> None:
        self.send_message(s, reply)
        self._audit_reply(s, "hello_refused", req, reply, role=req.role, arm=req.arm)

    def _verdict(self, s: SessionState, req: m.RequestBase, reply: m.Reply) -> None:
        """Send the verdict on a command, and audit it."""
        self.send_message(s, reply)
        self._audit_reply(s, "command", req, reply, cmd=f"s{s.serial}:{planner_cmd_id(req.id)}")

    def _audit_reply(
        self, s: SessionState, kind: str, req: m.RequestBase, reply: m.Reply, **fields: Any
    ) -> None:
        if reply.error is not None:
            fields.setdefault("reason", reply.error.reason)
        self.audit(kind, s, op=op_of(req), id=req.id, rc=int(reply.rc), code=reply.code, **fields)

    # ----------------------------------------------------------------- requests
    def _handle(self, s: SessionState, req: m.RequestBase) -> None:
        op = op_of(req)
        if isinstance(req, m.Hello):
            self._hello(s, req)
            return
        if s.role is None:
            self._reject(
                s, req, m.Reply.fail(req.id, ReturnId.UNAUTHORIZED, "say hello first", field="op")
            )
            return
        if op in m.PLANNER_NOT_IMPLEMENTED:
            self._reject(
                s, req, m.Reply.fail(req.id, ReturnId.NOT_IMPLEMENTED, not_implemented_reason(op))
            )
            return
        owner_only = op in m.MOTION_OPS or op in FORWARDED_OWNER or op == "stop"
        if owner_only and s.role != "application":
            self._reject(
                s,
                req,
                m.Reply.fail(req.id, ReturnId.NOT_OWNER, f"{s.role} sessions may not send {op}"),
            )
            return
        match req:
            case m.GetStatus():
                self.send_message(s, m.Reply.ok(req.id, status=self.status.status()))
            case m.TaskBegin():
                s.tasks[req.task] = "open"
                self.send_message(s, m.Reply.ok(req.id))
            case m.TaskEnd() if s.tasks.get(req.task) != "open":
                # a task marker ends what this session began: one never begun would raise a
                # task-finished flag another arm's work may wait for
                self._reject(
                    s,
                    req,
                    m.Reply.fail(
                        req.id,
                        ReturnId.STATUS_ERR,
                        f"task {req.task!r} was never begun on this session: taskBegin first",
                        field="task",
                    ),
                )
            case _ if op in COMMAND_OPS:
                self._command(s, req)
            case m.Stop():
                assert s.arm is not None
                self.apply(
                    self.planner.cancel_queued(s.arm, self._now, "stopped by the application")
                )
                self._forward(s, req)
            case m.Pause() | m.Resume() if s.arm is not None and self.connected[s.arm]:
                paused = isinstance(req, m.Pause)
                self.apply(self.planner.app_paused(s.arm, paused, self._now))
                self._forward(s, req)
            case _ if op in FORWARDED_OWNER or op in FORWARDED_READ:
                self._forward(s, req)
            case _:
                self._query(s, req)

    def _hello(self, s: SessionState, req: m.Hello) -> None:
        net = self.config.network
        if s.role is not None:
            self._hello_refused(
                s,
                req,
                m.Reply.fail(req.id, ReturnId.STATUS_ERR, "hello was already said", field="op"),
            )
            return
        if req.role == "controller":
            self._hello_refused(
                s,
                req,
                m.Reply.fail(
                    req.id,
                    ReturnId.NOT_IMPLEMENTED,
                    "controller adapters are reached through the cell file's endpoints",
                    field="role",
                ),
            )
            return
        if req.arm is not None and req.arm not in self.arm_names:
            self._hello_refused(
                s,
                req,
                m.Reply.fail(req.id, ReturnId.VALUE_ERR, f"no arm named {req.arm!r}", field="arm"),
            )
            return
        if req.role == "application":
            assert req.arm is not None
            secret = net.credentials.get(req.arm)
            if secret is not None and not same_secret(secret, req.credential):
                why = credential_refusal(req.credential, f"{req.arm}'s application")
                self.admission.throttle.warning(
                    "wrong_credential",
                    "hello refused for %s from %s: %s",
                    req.arm,
                    s.peer,
                    why,
                    now=self.wall(),
                )
                self._hello_refused(
                    s, req, m.Reply.fail(req.id, ReturnId.UNAUTHORIZED, why, field="credential")
                )
                return
            owner = self.owners.get(req.arm)
            if owner is not None and owner != s.serial:
                self._hello_refused(
                    s,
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
            self.owners[req.arm] = s.serial
            session_log.info("application %s owns %s (%s)", req.client or "?", req.arm, s.peer)
            self.audit("ownership_taken", s, role=req.role, arm=req.arm, client=req.client)
        else:
            secret = net.observer_credential
            if secret is not None and not same_secret(secret, req.credential):
                why = credential_refusal(req.credential, "an observer")
                self._hello_refused(
                    s, req, m.Reply.fail(req.id, ReturnId.UNAUTHORIZED, why, field="credential")
                )
                return
            why_full = self.admission.room_for_member()
            if why_full is not None:
                self._hello_refused(s, req, m.Reply.fail(req.id, ReturnId.RATE_LIMITED, why_full))
                self.admission.member_refused(s, why_full)
                return
        if req.role == "observer":
            self._tell_reservations()  # the others learn what changed before the snapshot
        s.role = req.role
        s.arm = req.arm
        self.admission.authenticated(s)
        app_arm = req.arm if req.role == "application" else None
        recovered = self.status.to_report(app_arm)
        info = m.SessionInfo(
            server=SERVER_NAME,
            role=req.role,
            arm=req.arm,
            arms=self.arm_names,
            maxLine=net.max_line_bytes,
            recovered=recovered or None,
        )
        self.send_message(s, m.Reply.ok(req.id, session=info))
        if req.role == "observer":
            self._reservation_snapshot(s)
        self.audit("hello_ok", s, client=req.client)
        self.status.greet(s, app_arm)
        if app_arm is not None:
            rec = self.planner.arm(app_arm)
            if rec.paused and rec.inflight is not None:
                # the new owner learns at once that its arm stands paused mid-motion
                ev = Held(rec.inflight_for, PAUSED_ORPHAN)
                self.send_message(
                    s, event_to_wire(ev, app_arm, self._now, self.request_ids[app_arm])
                )

    def _command(self, s: SessionState, req: m.RequestBase) -> None:
        assert s.arm is not None
        arm = s.arm
        if not self.accepting:
            self._verdict(
                s,
                req,
                m.Reply.fail(req.id, ReturnId.SHUTTING_DOWN, "the planner daemon is stopping"),
            )
            return
        if not self.connected[arm]:
            self._verdict(
                s,
                req,
                m.Reply.fail(
                    req.id, ReturnId.NOT_CONNECTED, f"controller of {arm} is not connected"
                ),
            )
            return
        rec = self.planner.arm(arm)
        arm_model = self.cell.arms[self.cell.arm_index(arm)]
        kin = arm_model.kin
        q_ref = rec.last_q_target if rec.last_q_target is not None else rec.q
        if (
            isinstance(req, m.MoveLinearCartesianAbs | m.MoveLinearCartesianRel)
            and arm_model.path_model != "linear"
        ):
            # the planner reserves the path it models; for a joint arm that is no straight line
            self._verdict(
                s,
                req,
                m.Reply.fail(
                    req.id,
                    ReturnId.NOT_IMPLEMENTED,
                    f"{arm}'s path model is {arm_model.path_model}: the planner models no "
                    "straight tool line for it",
                    field="op",
                ),
            )
            return
        if q_ref is None and isinstance(
            req, m.MovePTPCartesianRel | m.MovePTPJointRel | m.MoveLinearCartesianRel
        ):
            # a relative move needs the position it is relative to
            self._verdict(
                s,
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
            self._verdict(s, req, made.reply())
            return
        cmd = renamed(made, f"s{s.serial}:{planner_cmd_id(req.id)}")
        if any(c.id == cmd.id for c, _t in rec.queue):
            # Refused here, not by the planner: its rejection would be published under this
            # id and drop the wire id of the command still outstanding under it (and 5 and "5"
            # are the same planner id).
            self._verdict(
                s,
                req,
                m.Reply.fail(
                    req.id,
                    ReturnId.VALUE_ERR,
                    f"id {req.id!r} names a command still outstanding; use a new id",
                    field="id",
                ),
            )
            return
        entry = Entry(self.journal.boot, arm, cmd.id, req.id, s.serial, op_of(req), self._epoch())
        try:  # on disk (fsync'd) before the verdict: a crash after OK cannot lose it
            self.journal.accepted(entry)
        except JournalError as err:
            log.error("command %s of %s refused: %s", cmd.id, arm, err)
            self._verdict(s, req, m.Reply.fail(req.id, ReturnId.NG, f"cannot journal it: {err}"))
            return
        self.request_ids[arm][cmd.id] = req.id
        actions = self.planner.submit(arm, cmd, self._now)
        verdict: m.Reply = m.Reply.ok(req.id)
        for a in actions:
            if not isinstance(a, Notify) or getattr(a.event, "cmd_id", None) != cmd.id:
                continue
            match a.event:
                case Rejected(code=code, reason=reason):
                    verdict = reply_for_rejection(req.id, code, reason)
                    if code == "queue_full":
                        verdict = m.Reply.fail(req.id, ReturnId.FULL_MOTION_QUEUE_ERR, reason)
                    elif code in ("unreachable", "out_of_workspace", "bad_command"):
                        target = target_field(req, made, kin)
                        if target is not None and verdict.error is not None:
                            verdict = m.Reply.fail(
                                req.id, verdict.rc, verdict.error.reason, field=target
                            )
                case Accepted():
                    session_log.info("accepted %s on %s (%s)", cmd.id, arm, type(cmd).__name__)
                case _:
                    pass
        self._verdict(s, req, verdict)
        self.apply(actions)

    def _forward(self, s: SessionState, req: m.RequestBase) -> None:
        arm = s.arm
        if arm is None:
            self.send_message(
                s,
                m.Reply.fail(
                    req.id, ReturnId.VALUE_ERR, "name an arm in hello to use this", field="arm"
                ),
            )
            return
        if not self.connected[arm]:
            self.send_message(
                s,
                m.Reply.fail(
                    req.id, ReturnId.NOT_CONNECTED, f"controller of {arm} is not connected"
                ),
            )
            return
        fwd = req.model_copy(update={"id": f"fwd-{s.serial}-{req.id}"})
        self._forwarded[(s.serial, req.id)] = (arm, str(getattr(req, "op", "")))
        self._out.append(Forward(arm, s.serial, req.id, fwd))

    def _query(self, s: SessionState, req: m.RequestBase) -> None:
        arm = s.arm
        if arm is None:
            self.send_message(
                s,
                m.Reply.fail(
                    req.id, ReturnId.VALUE_ERR, "name an arm in hello to use this", field="arm"
                ),
            )
            return
        a = self.cell.arms[self.cell.arm_index(arm)]
        cfg = self.config.arm(arm)
        rec = self.planner.arm(arm)
        q = self.q_latest[arm]
        reply: m.Reply
        match req:
            case m.GetFeedbackPosJoint() | m.GetFeedbackPosCartesian() if q is None:
                reply = m.Reply.fail(req.id, ReturnId.NOT_CONNECTED, f"no feedback from {arm} yet")
            case m.GetFeedbackPosJoint() if q is not None:
                reply = m.Reply.ok(req.id, pos=q_to_jointpos(q))
            case m.GetFeedbackPosCartesian() if q is not None:
                reply = m.Reply.ok(req.id, pos=X_to_carpos(a.kin.fk(q)))
            case m.GetState():
                on = self.connected[arm] and not self.servo_off[arm]
                state = STATE_SERVO_ON if on else 0
                if rec.state == "BUSY":
                    state |= STATE_MOVING
                if len(rec.queue) >= MAX_QUEUE:
                    state |= STATE_BUFFER_FULL
                if self.status.holding:
                    state |= STATE_RECOVERING
                reply = m.Reply.ok(req.id, state=state)
            case m.GetManipInfo():
                info = m.ManipInfo(
                    manufactur="cospace",
                    type=cfg.model,
                    axisNum=a.kin.nq,
                    cmdCycle=max(1, round(self.config.timing.sampling_period_s * 1000)),
                    isGripper=True,
                )
                reply = m.Reply.ok(req.id, manipInfo=info)
            case m.GetSoftLimitJoint():
                limits = tuple(
                    m.LimitValue(upper=float(u), lower=float(lo))
                    for lo, u in zip(a.kin.q_lower, a.kin.q_upper, strict=True)
                )
                reply = m.Reply.ok(req.id, softLimit=limits)
            case m.GetSoftLimitCartesian():
                # the arm's own limits: the box of its tool's reach (targets outside are refused)
                lo, hi = self.cell.reach_box(a.index)
                lim = [m.LimitValue(upper=float(hi[i]), lower=float(lo[i])) for i in range(3)]
                reply = m.Reply.ok(req.id, xLimit=lim[0], yLimit=lim[1], zLimit=lim[2])
            case m.GetBaseOffset():
                X = cfg.X_WB
                offset = tuple(tuple(float(v) for v in row) for row in X[:3])
                reply = m.Reply.ok(req.id, offset=offset)
            case m.GetHome():
                reply = m.Reply.ok(req.id, jointPoint=q_to_jointpos(a.home_q))
            case _:
                reply = m.Reply.fail(
                    req.id, ReturnId.NOT_IMPLEMENTED, f"{op_of(req)} is not supported"
                )
        self.send_message(s, reply)

    # ---------------------------------------------------------------- controllers
    def position_known(self, arm: str) -> bool:
        """True when the planner knows ``arm``'s position (after a reconnect it does not until
        the arm is read back standing)."""
        return self.planner.arm(arm).q is not None

    def link_up(self, arm: str, now: float, *, authorities: bool = False) -> list[DaemonOutput]:
        """``arm``'s controller link is up (its hello answered); ``authorities``: its hello
        said it enforces movement authorities (else no guarded release for it)."""
        self._now = now
        self.connected[arm] = True
        self.planner.arm(arm).authorities = authorities
        self.apply(self.planner.link_restored(arm, now))
        return self._take()

    def link_lost(self, arm: str, now: float) -> list[DaemonOutput]:
        """``arm``'s controller link went down: nothing is freed; the planner holds releases
        and fails the motion in flight with an unknown outcome."""
        self._now = now
        self.connected[arm] = False
        self.apply(self.planner.link_lost(arm, now))
        return self._take()

    def feedback(
        self,
        arm: str,
        q: FloatArray,
        seq: int | None,
        now: float,
        planner_seq: int | None,
        t_controller: float | None = None,
    ) -> list[DaemonOutput]:
        """A feedback report of ``arm`` (q in rad; ``seq`` as the controller numbered it;
        ``t_controller`` its measurement time on the controller's clock, s): observers get every
        :data:`POSITION_EVENT_EVERY`-th as a ``position`` event; the planner gets it under
        ``planner_seq`` unless that is None (withheld after a reconnect until the arm is seen
        standing)."""
        self._now = now
        self.q_latest[arm] = q
        self._fb_count[arm] += 1
        if self._fb_count[arm] % POSITION_EVENT_EVERY == 0:
            observers = self.observers_of(arm)
            if observers:
                data = encode(position_event(arm, now, q, seq))
                for s in observers:
                    self.send(s, data)
        if planner_seq is not None:
            # in two parts: a hold the update decides is written (``urgent``) before the
            # waiting heads of other arms are tried
            acts, due = self.planner.feedback_update(
                arm, q, now, seq=planner_seq, t_controller=t_controller
            )
            self.apply(acts)
            if due:
                self.apply(self.planner.release_heads(now))
        return self._take()

    def clock_round_trip(
        self, arm: str, t_sent: float, t_controller: float, t_received: float
    ) -> list[DaemonOutput]:
        """A reply from ``arm``'s controller stamped ``t_controller`` (its clock) to a request
        sent at planner time ``t_sent`` and received at ``t_received`` (s)."""
        self._now = t_received
        self.apply(self.planner.clock_round_trip(arm, t_sent, t_controller, t_received))
        return self._take()

    def motion_done(
        self, arm: str, cmd_id: str, now: float, feedback_seq: int | None
    ) -> list[DaemonOutput]:
        """``arm``'s controller reports command ``cmd_id`` done."""
        self._now = now
        self.apply(self.planner.motion_done(arm, cmd_id, now, feedback_seq))
        return self._take()

    def motion_failed(
        self, arm: str, cmd_id: str, reason: str, now: float, feedback_seq: int | None = None
    ) -> list[DaemonOutput]:
        """``arm``'s controller reports command ``cmd_id`` failed (or it was never sent)."""
        self._now = now
        self.apply(self.planner.motion_failed(arm, cmd_id, reason, now, feedback_seq))
        return self._take()

    def command_refused(self, arm: str, cmd_id: str, reason: str, now: float) -> list[DaemonOutput]:
        """The controller refused released command ``cmd_id``, or it could not be sent."""
        return self.motion_failed(arm, cmd_id, reason, now)

    def controller_report(self, arm: str, msg: m.Message, now: float) -> list[DaemonOutput]:
        """A report the planner does not consume (e.g. a ground-truth fault): log and relay."""
        self._now = now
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
        for s in self.observers_of(arm):
            self.send(s, data)
        return self._take()

    # ------------------------------------------------------------------- actions
    def planner_event(self, arm: str, event: PlannerEvent, now: float) -> list[DaemonOutput]:
        """Publish one planner event (as :meth:`publish`): its outputs."""
        self._now = now
        self.publish(arm, event)
        return self._take()

    def apply(self, actions: Iterable[Action]) -> None:
        """Turn the planner's actions into outputs: first what goes to the controllers
        (releases, authorities, holds, stops, resumes, in their order), then the events for
        clients (in theirs), so that no event's encoding delays a release or a hold
        (:attr:`urgent`)."""
        acts = list(actions)
        given: list[tuple[Authorize, float]] = []
        for act in acts:
            match act:
                case Release():
                    self._note_release(act)
                    if self.status.holding:
                        self.status.check()  # the last position just came in: say so first
                    log.debug("release %s %s for %s", act.arm, act.command.id, act.for_cmd)
                    self.journal.released(act.arm, act.for_cmd)
                    self.audit(
                        "release", arm=act.arm, cmd=act.for_cmd, controller_cmd=act.command.id
                    )
                    self._emit(SendCommand(act.arm, act.command))
                case Authorize():
                    request = m.SetMovementAuthority(
                        id=self._control_id("auth"),
                        cmdId=act.cmd_id,
                        limit=act.limit,
                        qLimit=act.q_limit,
                        ttl=max(act.expires - self._now, 1e-3),
                    )
                    self._emit(SendControl(act.arm, request))
                    given.append((act, request.ttl))
                case Hold():
                    self._control(act.arm, "hold", m.Pause(id=self._control_id("hold")), act.why)
                case Stop():
                    self._control(act.arm, "stop", m.Stop(id=self._control_id("stop")), act.why)
                case Resume():
                    self._control(act.arm, "resume", m.Resume(id=self._control_id("resume")), "")
        for auth, ttl in given:
            observers = self.observers_of(auth.arm)
            if observers:
                event = AuthorityGiven(auth.cmd_id, auth.limit, auth.q_limit, ttl)
                data = encode(event_to_wire(event, auth.arm, self._now))
                for s in observers:
                    self.send(s, data)
        for act in acts:
            if isinstance(act, Notify):
                self.publish(act.arm, act.event)

    def _emit(self, out: SendCommand | SendControl) -> None:
        """A release or control: to :attr:`urgent` at once when set, else with the outputs."""
        if self.urgent is not None:
            self.urgent(out)
        else:
            self._out.append(out)

    def _note_release(self, act: Release) -> None:
        """Count how long an application command waited for its own release."""
        cmd = act.command
        if isinstance(cmd, PtpMove) and cmd.origin != "app":
            return
        if act.for_cmd not in self.request_ids[act.arm]:
            return
        for queued, t_submit in self.planner.arm(act.arm).queue:
            if queued.id == act.for_cmd:
                self.release_waits.append((act.arm, max(self._now - t_submit, 0.0)))
                break
        if len(self.release_waits) > 10_000:  # nobody takes them: keep memory bounded
            del self.release_waits[:5_000]

    def take_release_waits(self) -> list[tuple[str, float]]:
        """The release waits noted since the last call (for the metrics histogram)."""
        out, self.release_waits = self.release_waits, []
        return out

    def _control_id(self, kind: str) -> str:
        return f"{kind}-p{next(self._control_ids)}"

    def _control(self, arm: str, kind: str, request: m.RequestBase, why: str) -> None:
        log.info("%s %s %s", kind, arm, why)
        self.audit(kind, arm=arm, reason=why)
        self._emit(SendControl(arm, request))

    def publish(self, arm: str, event: PlannerEvent) -> None:
        """A planner event to ``arm``'s application and to observers; ids of finished commands
        are forgotten and their journal entries ended (after the event went out)."""
        wire = event_to_wire(event, arm, self._now, self.request_ids[arm])
        if isinstance(event, Fault):
            level = logging.WARNING if event.active else logging.INFO
            what = "raised" if event.active else "cleared"
            log.log(level, "fault %s on %s: %s", what, arm, event.reason)
            self.audit(
                "fault",
                arm=arm,
                code=event.code,
                reason=event.reason,
                active=event.active,
                source="planner",
            )
        data = encode(wire)
        owner = self.owners.get(arm)
        if owner is not None and owner in self.sessions:
            self.send(self.sessions[owner], data)
        for s in self.observers_of(arm):
            self.send(s, data)
        match event:
            case Fault(active=True):
                self.tally[("faults", arm, event.code)] += 1
            case Held():
                self.tally[("holds", arm, "")] += 1
            case _:
                pass
        match event:
            case Done() | Failed() | Rejected():
                if self.request_ids[arm].pop(event.cmd_id, None) is not None:
                    self.tally[("commands", arm, type(event).__name__.lower())] += 1
                outcome = type(event).__name__.lower()
                self._out.append(JournalEnded(arm, event.cmd_id, outcome))  # after the event
            case TaskDone():
                # a taskEnd marker ends without a Done of its own: forget the ids of every
                # command no longer in the arm's queue (finished markers), so the map does not
                # grow
                queued = {c.id for c, _t in self.planner.arm(arm).queue}
                ids = self.request_ids[arm]
                for cid in [c for c in ids if c not in queued]:
                    del ids[cid]
                for e in self.journal.open_of(arm):
                    if e.op == "taskEnd" and e.cmd not in queued:
                        self._out.append(JournalEnded(arm, e.cmd, "done"))
            case _:
                pass


__all__ = ["MIN_STALE_WALL_S", "POSITION_EVENT_EVERY", "DaemonCore", "JournalPort"]
