"""One client connection to the daemon, as the asyncio shell moves it: bytes in, lines to the
core, the core's bytes out.

The rules of a session (``hello``, roles, credentials, ownership, budgets, what every request
is answered) are the core's (:mod:`cospace.server.daemon.daemon_core`).  This module holds only
what needs the socket:

- reading: lines are cut with the size limit (an over-long line is answered and ends the
  session); one read (at most :data:`READ_CHUNK` bytes) is handled per loop turn, and an
  observer's lines are handed to the core by the daemon's
  :class:`~cospace.server.daemon.observer_queue.ObserverQueue`, a bounded slice of work per
  loop turn, so that no client — least of all observers streaming queries — holds the loop
  while application commands and controller reports wait (motion first);
- writing: a client that does not read its events is disconnected once its send buffer passes
  :data:`MAX_SEND_BUFFER`, so a slow client can never stall the planner;
- closing: a session closed while its client was still sending lingers (half-closed, dropping
  input) so that the reason reaches the client instead of a reset.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import TYPE_CHECKING

from cospace.protocol.errors import LineTooLong
from cospace.protocol.framing import LineDecoder

if TYPE_CHECKING:
    from cospace.server.daemon.service import PlannerDaemon

log = logging.getLogger("cospace.session")

MAX_SEND_BUFFER = 1 << 20
"""Bytes a client may leave unread before it is disconnected (1 MiB)."""
READ_CHUNK = 1 << 16
"""Bytes read from a client at a time (one read per loop turn)."""
LINGER_S = 1.0
"""Wall seconds a session closed while its client was still sending (a line over the limit,
too many requests before hello) goes on reading and dropping input, so that the reason reaches
the client instead of a reset: 1 s lets a client finish a write of a few MB on loopback."""
LINGER_BYTES = 16 << 20
"""Bytes a lingering session drops at most (16 MiB) before it closes anyway."""
LINGER_CLOSE_S = 1.0
"""Wall seconds a lingering close waits for its transport to close (a reset peer: at once)."""
MAX_LINGERING = 32
"""Sessions lingering at once, at most (beyond it they close at once): each holds an fd for up
to LINGER_S outside the budgets of :mod:`cospace.server.daemon.admission`."""


class ClientConnection:
    """An application or observer connection (see module docstring); ``number`` is its
    session number in the core."""

    def __init__(
        self,
        daemon: PlannerDaemon,
        number: int,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
    ) -> None:
        self.daemon = daemon
        self.number = number
        self.reader = reader
        self.writer = writer
        self._closed = False
        self._ended = False
        self._linger = False

    @property
    def role(self) -> str | None:
        """The session's role after ``hello`` (None before)."""
        s = self.daemon.core.session(self.number)
        return None if s is None else s.role

    # ------------------------------------------------------------------ output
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
            self._closed = True
            transport.abort()
            self.daemon.carry_out(self.daemon.core.slow_reader(self.number, self.daemon.now()))
            return
        try:
            self.writer.write(data)
        except (RuntimeError, ConnectionError, OSError) as err:  # never the caller's problem
            log.info("session %d write failed: %s", self.number, err)
            self._closed = True
            transport.abort()

    def close(self, *, linger: bool = False) -> None:
        """Close after what was written (``linger``: see the module docstring; only while the
        client is still sending, and at most :data:`MAX_LINGERING` at once)."""
        if self._closed:
            return
        self._closed = True
        d = self.daemon
        if (
            linger
            and d.lingering < MAX_LINGERING
            and not self.writer.transport.is_closing()
            and self.writer.can_write_eof()
        ):
            self._linger = True
            d.lingering += 1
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
            self.daemon.lingering -= 1
            self.writer.close()
            # take the transport's closing exception (a peer that reset while its input was
            # dropped): asyncio keeps it on the stream protocol's "closed" future, and reports
            # it as never retrieved if nobody waits for the close (seen in CI, plain asyncio)
            with contextlib.suppress(Exception):
                async with asyncio.timeout(LINGER_CLOSE_S):
                    await self.writer.wait_closed()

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
    def _handle(self, item: bytes | LineTooLong) -> bool:
        """Hand one line (or an over-long one's refusal) to the core and carry out what it
        returns; False once this connection is closed."""
        d = self.daemon
        if self._closed:
            return False
        if isinstance(item, LineTooLong):
            self._ended = True  # the core answered and closed it: read no more
            d.carry_out(d.core.line_too_long(self.number, item.reply(), item.reason, d.now()))
            return False
        d.hold_timing.input("client")
        if d.metrics is None:
            d.carry_out(d.core.receive_line(self.number, item, d.now()))
        else:
            role = self.role
            t0 = time.perf_counter()
            d.carry_out(d.core.receive_line(self.number, item, d.now()))
            d.metrics.observe_request(role, time.perf_counter() - t0)
        return not self._closed

    async def run(self) -> None:
        """Read and hand lines to the core until the client leaves or the core closes it; an
        observer's lines go through the daemon's :class:`ObserverQueue` (motion first)."""
        d = self.daemon
        decoder = LineDecoder(max_line=d.config.network.max_line_bytes)
        try:
            while not self._closed:
                data = await self.reader.read(READ_CHUNK)
                if not data:
                    break
                items = decoder.feed(data)
                if self.role == "observer":
                    await d.observer_lines.handle(items, self._handle)
                    if self._closed or self._ended:
                        return
                    continue
                for item in items:
                    if not self._handle(item):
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
