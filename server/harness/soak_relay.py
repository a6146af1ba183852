"""A loopback TCP relay between the daemon and one simulated controller, which can *cut* the
controller link (``cospace verify soak``, :mod:`cospace.server.harness.soak`).

The daemon dials the relay instead of the simulator's endpoint; each connection it opens is
piped to a new connection to the simulator.  :meth:`LinkRelay.cut` resets both sides of every
piped connection (as a pulled cable or a crashed adapter would; the simulated arm goes on with
its motion) and, until :meth:`LinkRelay.restore`, resets every new connection at once, so the
daemon's redials fail until the link is restored.  Only loopback addresses are used.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct

HOST = "127.0.0.1"
CHUNK = 65536


def _reset(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    with contextlib.suppress(OSError, AttributeError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    writer.transport.abort()


class LinkRelay:
    """A relay from a free loopback port to ``HOST:target`` that can cut what it carries."""

    def __init__(self, target: int) -> None:
        self.target = target
        self.port = 0
        self.cut_now = False
        self.cuts = 0
        self.connections = 0
        """Connections the daemon opened through the relay (its first dial and redials)."""
        self._server: asyncio.Server | None = None
        self._pairs: set[tuple[asyncio.StreamWriter, asyncio.StreamWriter]] = set()
        self._tasks: set[asyncio.Task[None]] = set()

    async def start(self) -> int:
        """Listen; the port to give the daemon."""
        self._server = await asyncio.start_server(self._accept, HOST, 0)
        self.port = int(self._server.sockets[0].getsockname()[1])
        return self.port

    def cut(self) -> None:
        """Reset every piped connection; refuse new ones until :meth:`restore`."""
        self.cut_now = True
        self.cuts += 1
        for a, b in list(self._pairs):
            _reset(a)
            _reset(b)
        self._pairs.clear()

    def restore(self) -> None:
        """Pipe new connections again (the daemon redials)."""
        self.cut_now = False

    @property
    def open_pairs(self) -> int:
        """Piped connections open now."""
        return len(self._pairs)

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.cut_now:
            _reset(writer)
            return
        try:
            up_r, up_w = await asyncio.open_connection(HOST, self.target)
        except OSError:
            _reset(writer)
            return
        self.connections += 1
        pair = (writer, up_w)
        self._pairs.add(pair)
        loop = asyncio.get_running_loop()
        for src, dst in ((reader, up_w), (up_r, writer)):
            t = loop.create_task(self._pipe(src, dst, pair))
            self._tasks.add(t)
            t.add_done_callback(self._tasks.discard)

    async def _pipe(self, src: asyncio.StreamReader, dst: asyncio.StreamWriter,
                    pair: tuple[asyncio.StreamWriter, asyncio.StreamWriter]) -> None:  # fmt: skip
        try:
            while data := await src.read(CHUNK):
                dst.write(data)
                await dst.drain()
        except (ConnectionError, OSError):
            pass
        # one side ended: end the other (a half-open controller link helps nobody)
        if pair in self._pairs:
            self._pairs.discard(pair)
            for w in pair:
                w.close()

    async def close(self) -> None:
        """Stop listening and drop everything."""
        if self._server is not None:
            self._server.close()
        for a, b in list(self._pairs):
            _reset(a)
            _reset(b)
        self._pairs.clear()
        for t in list(self._tasks):
            t.cancel()
        for t in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
