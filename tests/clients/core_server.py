"""The real daemon for the client tests, behind a wire tap.

:class:`CoreServer` runs the planner daemon itself
(:class:`~cospace.server.daemon.service.PlannerDaemon` over
:class:`~cospace.server.daemon.daemon_core.DaemonCore`) on the paper cell, with the emulated
controllers (:class:`~cospace.sim_backend.mli_server.SimServer`) in the test's event loop at
:data:`SPEED` times real time.  Clients connect to the tap (:attr:`CoreServer.port`), a loopback
proxy in front of the daemon that

- records what each session sent (:attr:`CoreServer.sessions`, :meth:`CoreServer.requests`) and a
  log of requests and task flags in the order they crossed it (:attr:`CoreServer.log`);
- can misbehave the way a broken network or a broken peer would, which the real daemon never
  does: raw garbage after the hello reply (:attr:`CoreServer.after_hello`), a hang-up on an op
  (:attr:`CoreServer.hang_up_on`), a reply rewritten on its way back
  (:attr:`CoreServer.rewrite_reply`, e.g. a wrong id), and events slipped in just before the
  reply to the next motion command (:attr:`CoreServer.before_next_reply`, a race).

Everything else — hello, credentials, ownership, refusals, events, task flags, recovery after a
restart — is the daemon's own behaviour, so the client tests cannot drift from it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cospace.clients.scenarios.table3 import TABLE3
from cospace.protocol import messages as m
from cospace.protocol.framing import LineDecoder, decode_request, encode
from cospace.robots.cell import CellConfig
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core.cell_model import CellModel
from cospace.server.daemon.service import PlannerDaemon
from cospace.sim_backend.mli_server import SimServer, solve_start_q

FloatArray = npt.NDArray[np.float64]

SPEED = 20.0
"""Sim (and planner) seconds per wall second."""
READY_TIMEOUT_S = 15.0
"""Wall seconds for the daemon to reach every controller and know every arm's position."""


def table3_start(config: CellConfig) -> dict[str, FloatArray]:
    """Each arm at its first Table 3 pose (C11, C21), as ``cospace sim --start table3`` (rad)."""
    return {
        arm: solve_start_q(config, arm, tool_pose_mm_deg(*program[0][1]))
        for arm, program in TABLE3.items()
    }


@dataclass
class TapSession:
    """One client connection through the tap: what it said and who it is."""

    role: str | None = None
    arm: str | None = None
    requests: list[m.RequestBase] = field(default_factory=list)
    by_id: dict[object, m.RequestBase] = field(default_factory=dict)


class CoreServer:
    """The daemon, its emulated controllers and the tap; ``await start()``, then connect to
    :attr:`port`; ``await close()`` at the end."""

    def __init__(
        self,
        config: CellConfig,
        cell: CellModel,
        *,
        q_start: dict[str, FloatArray] | None = None,
        journal: Path | None = None,
        speed: float = SPEED,
    ) -> None:
        self.config = config
        self.cell = cell
        self.q_start = table3_start(config) if q_start is None else q_start
        """Where the emulated arms start (rad); default their first Table 3 pose."""
        self.journal = journal
        self.speed = speed
        self.sim: SimServer | None = None
        self.daemon: PlannerDaemon | None = None
        self.port = 0
        self.sessions: list[TapSession] = []
        self.log: list[str] = []
        """``"ARM OP [TASK]"`` per request and ``"ARM taskDone TASK"`` per task flag, in the
        order they crossed the tap (ARM is ``None`` before the session's hello)."""
        self._flags: set[tuple[str, str, float]] = set()
        self._tap: asyncio.Server | None = None
        self._pumps: set[asyncio.Task[None]] = set()
        self._transports: set[asyncio.WriteTransport] = set()
        self._handlers: set[asyncio.Task[None]] = set()
        # misbehaviour
        self.after_hello: list[bytes] = []
        """Raw lines sent to the client right after each hello reply."""
        self.hang_up_on: str | None = None
        """Close the client's connection, without forwarding, on the first request of this op."""
        self.rewrite_reply: Callable[[m.RequestBase, dict[str, Any]], m.Reply | None] | None = None
        """Given a request and the daemon's reply to it, a reply to send instead (or None)."""
        self.before_next_reply: list[m.EventBase] = []
        """Sent, unannounced, just before the daemon's reply to the next motion command."""

    # ------------------------------------------------------------------ lifecycle

    @property
    def d(self) -> PlannerDaemon:
        assert self.daemon is not None
        return self.daemon

    async def start(self) -> int:
        self.sim = SimServer(
            self.config,
            speed=self.speed,
            ports={a.name: 0 for a in self.config.arms},
            q_start=self.q_start,
        )
        await self.sim.start()
        self.daemon = PlannerDaemon(
            self.config,
            host="127.0.0.1",
            port=0,
            controllers={arm: ("127.0.0.1", p) for arm, p in self.sim.ports.items()},
            time_scale=self.speed,
            cell=self.cell,
            journal=None if self.journal is None else str(self.journal),
        )
        await self.daemon.start()
        await self.wait_ready()
        self._tap = await asyncio.start_server(self._on_client, "127.0.0.1", 0)
        self.port = int(self._tap.sockets[0].getsockname()[1])
        return self.port

    async def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> None:
        """Until every controller link is up and every arm's position is known."""
        planner = self.d.planner
        async with asyncio.timeout(timeout):
            while (
                planner.holding_all() is not None
                or any(r.q is None or r.stale for r in planner.arms)
                or not all(link.connected for link in self.d.links.values())
            ):
                await asyncio.sleep(0.01)

    async def pendant_stop(self, arm: str, timeout: float = READY_TIMEOUT_S) -> None:
        """Once ``arm``'s controller is executing a command, an operator stops the arm at the
        controller (:meth:`~cospace.sim_backend.mli_server.SimServer.pendant_stop`): the
        command ends failed, ``stopped``."""
        assert self.sim is not None
        controller = self.sim.endpoints[arm].controller
        async with asyncio.timeout(timeout):
            while not controller.busy:
                await asyncio.sleep(0.005)
        self.sim.pendant_stop(arm)

    async def wait_unowned(self, arm: str, timeout: float = READY_TIMEOUT_S) -> None:
        """Until no application owns ``arm`` (the daemon has seen its session end)."""
        async with asyncio.timeout(timeout):
            while arm in self.d.owners:
                await asyncio.sleep(0.01)

    async def close(self) -> None:
        """The tap, then the daemon, then the controllers: each even if an earlier one failed
        (that error is raised after).  A listener left open when the test's loop closes hangs
        uvloop's ``Loop.close()`` under ``filterwarnings = error``: the ResourceWarning for the
        unclosed handle is raised inside its walk over the handles, which then skips closing
        it, and the loop waits on it forever."""
        try:
            await self._close_tap()
        finally:
            try:
                if self.daemon is not None:
                    await self.daemon.shutdown(drain_timeout=1.0)
            finally:
                if self.sim is not None:
                    await self.sim.stop()

    async def _close_tap(self) -> None:
        if self._tap is not None:
            self._tap.close()
        for task in self._pumps:
            task.cancel()
        ended = await asyncio.gather(*self._pumps, return_exceptions=True)
        for transport in list(self._transports):  # what is left unsent at the end is no one's
            transport.abort()
        # each closes its two ends before the loop ends
        ended += await asyncio.gather(*self._handlers, return_exceptions=True)
        if self._tap is not None:
            await self._tap.wait_closed()
        _raise_unexpected(ended)

    def requests(self, arm: str, role: str = "application") -> list[m.RequestBase]:
        """Every request the ``role`` sessions of ``arm`` sent, in order."""
        return [r for s in self.sessions if s.arm == arm and s.role == role for r in s.requests]

    # ------------------------------------------------------------------ the tap

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        session = TapSession()
        self.sessions.append(session)
        me = asyncio.current_task()
        if me is not None:
            self._handlers.add(me)
        up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.d.port)
        ends = {writer.transport, up_writer.transport}
        self._transports |= ends
        loop = asyncio.get_running_loop()
        pumps = [
            loop.create_task(self._upstream(session, reader, up_writer)),
            loop.create_task(self._downstream(session, up_reader, writer)),
        ]
        self._pumps.update(pumps)
        try:
            await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in pumps:
                task.cancel()
            try:
                for task in pumps:
                    with contextlib.suppress(asyncio.CancelledError, ConnectionError):
                        await task
            finally:  # both ends closed whatever a pump raised
                self._pumps.difference_update(pumps)
                writer.close()
                up_writer.close()
                self._transports -= ends
                if me is not None:
                    self._handlers.discard(me)

    async def _upstream(
        self, s: TapSession, reader: asyncio.StreamReader, up: asyncio.StreamWriter
    ) -> None:
        """Client → daemon: record each request, forward it (or hang up)."""
        decoder = LineDecoder()
        with contextlib.suppress(ConnectionError):
            await self._pump_up(s, decoder, reader, up)

    async def _pump_up(
        self,
        s: TapSession,
        decoder: LineDecoder,
        reader: asyncio.StreamReader,
        up: asyncio.StreamWriter,
    ) -> None:
        while data := await reader.read(65536):
            for line in decoder.feed(data):
                if isinstance(line, bytes):
                    req = decode_request(line)
                    if isinstance(req, m.RequestBase):
                        op = str(getattr(req, "op", ""))
                        task = getattr(req, "task", None)
                        s.requests.append(req)
                        s.by_id[req.id] = req
                        self.log.append(f"{s.arm} {op}" + (f" {task}" if task else ""))
                        if op == self.hang_up_on:
                            return
                        if isinstance(req, m.Hello):
                            s.role, s.arm = req.role, req.arm
                    if up.is_closing():  # the daemon hung up (uvloop: a write would raise)
                        return
                    up.write(line + b"\n")
                else:
                    return  # over the tap's line limit: the daemon would end the session too
            await up.drain()

    async def _downstream(
        self, s: TapSession, up_reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        """Daemon → client: pass every line on, applying the misbehaviours."""
        with contextlib.suppress(ConnectionError):
            await self._pump_down(s, up_reader, writer)

    async def _pump_down(
        self, s: TapSession, up_reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        decoder = LineDecoder(max_line=1 << 24)
        while data := await up_reader.read(65536):
            out: list[bytes] = []
            for line in decoder.feed(data):
                assert isinstance(line, bytes)
                obj = json.loads(line)
                if "event" in obj:
                    if obj["event"] == "taskDone":
                        key = (str(obj["arm"]), str(obj["task"]), float(obj["t"]))
                        if key not in self._flags:
                            self._flags.add(key)
                            self.log.append(f"{obj['arm']} taskDone {obj['task']}")
                    out.append(line + b"\n")
                    continue
                req = s.by_id.pop(obj.get("re"), None)
                if req is not None and str(getattr(req, "op", "")) in m.MOTION_OPS:
                    out.extend(encode(ev) for ev in self.before_next_reply)
                    self.before_next_reply = []
                replaced = None
                if req is not None and self.rewrite_reply is not None:
                    replaced = self.rewrite_reply(req, obj)
                out.append(line + b"\n" if replaced is None else encode(replaced))
                if isinstance(req, m.Hello):
                    if obj.get("code") != "OK":
                        s.role = s.arm = None
                    out.extend(self.after_hello)
            if writer.is_closing():  # the client hung up (uvloop: a write would raise)
                return
            writer.write(b"".join(out))
            await writer.drain()


def _raise_unexpected(ended: Iterable[object]) -> None:
    """Raise the first error of ``ended`` (gathered results) that is not a hang-up or a cancel."""
    for result in ended:
        if isinstance(result, BaseException) and not isinstance(
            result, asyncio.CancelledError | ConnectionError
        ):
            raise result
