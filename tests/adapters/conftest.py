"""Fixtures for the Yaskawa adapter tests: the HSES emulator on ephemeral UDP ports and the
adapter in front of it, over loopback."""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import AsyncIterator, Callable
from typing import Any, ClassVar

import pytest_asyncio

from cospace.adapters.yaskawa.endpoint import YaskawaEndpoint
from cospace.robots.cell import CellConfig, parse_cell
from cospace.sim_backend.hses.server import HsesSimServer, UdpFaults
from tests.sim_backend.conftest import TOOL_DOWN_HOME
from tests.sim_backend.hses_cells import hses_cell_data

SPEED = 4.0
"""Controller (sim) seconds per wall second."""
TIMEOUT_S = 10.0

Msg = dict[str, Any]


class Peer:
    """A JSON-lines client of the adapter's MLI endpoint that keeps every message it gets.

    Every peer still open when its rig is torn down is aborted there (:meth:`abort_all`): a
    test that fails between ``connect`` and ``close`` would otherwise leave a socket to be
    collected in a later test (a ``ResourceWarning`` failing that test) or on a closed loop."""

    open_peers: ClassVar[set[Peer]] = set()

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer
        self.seen: list[Msg] = []
        self._next = 1
        Peer.open_peers.add(self)

    @classmethod
    async def abort_all(cls) -> None:
        """Abort every peer not closed yet and let the loop run their connection_lost."""
        peers, cls.open_peers = list(cls.open_peers), set()
        for peer in peers:
            peer.writer.transport.abort()
        for peer in peers:
            with contextlib.suppress(Exception):
                await peer.writer.wait_closed()

    @classmethod
    async def connect(cls, port: int, hello: bool = True) -> Peer:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        peer = cls(reader, writer)
        if hello:
            reply = await peer.request("hello", role="application", arm="arm1", client="test")
            assert reply["rc"] == 0, reply
        return peer

    async def send(self, op: str, **fields: Any) -> int:
        rid = self._next
        self._next += 1
        self.writer.write((json.dumps({"v": 1, "id": rid, "op": op, **fields}) + "\n").encode())
        await self.writer.drain()
        return rid

    async def read(self) -> Msg:
        line = await asyncio.wait_for(self.reader.readline(), TIMEOUT_S)
        assert line, "connection closed"
        msg: Msg = json.loads(line)
        self.seen.append(msg)
        return msg

    async def until(self, pred: Callable[[Msg], bool], timeout: float = TIMEOUT_S) -> Msg:
        async with asyncio.timeout(timeout):
            while True:
                msg = await self.read()
                if pred(msg):
                    return msg

    async def since(
        self, mark: int, pred: Callable[[Msg], bool], timeout: float = TIMEOUT_S
    ) -> Msg:
        """The first message matching ``pred`` from ``seen[mark]`` on, read already (while
        waiting for a reply, say) or still to come."""
        for msg in self.seen[mark:]:
            if pred(msg):
                return msg
        return await self.until(pred, timeout)

    async def request(self, op: str, **fields: Any) -> Msg:
        rid = await self.send(op, **fields)
        return await self.until(lambda msg: msg.get("re") == rid)

    async def close(self) -> None:
        Peer.open_peers.discard(self)
        self.writer.close()
        with contextlib.suppress(ConnectionError, OSError):
            await self.writer.wait_closed()


class Rig:
    """The emulator and the adapter for arm1, wired through loopback."""

    def __init__(self, emulator: HsesSimServer, adapter: YaskawaEndpoint, cell: CellConfig):
        self.emulator, self.adapter, self.cell = emulator, adapter, cell

    @property
    def robot(self) -> Any:
        return self.emulator.robots["arm1"]


def adapter_cell(emulator: HsesSimServer, **extra: Any) -> CellConfig:
    """The test cell with the arms' HSES addresses where ``emulator`` listens."""
    ports = emulator.ports
    data = hses_cell_data((ports["arm1"], ports["arm2"]), **extra)
    data["arms"][0]["controller"] = "127.0.0.1:0"
    return parse_cell(data, "<adapter test cell>")


async def make_rig(faults: UdpFaults | None = None, **extra: Any) -> Rig:
    emulator = HsesSimServer(
        parse_cell(hses_cell_data(), "<hses>"),
        speed=SPEED,
        ports={"arm1": 0, "arm2": 0},
        q_start={"arm1": TOOL_DOWN_HOME, "arm2": TOOL_DOWN_HOME},
        faults=faults,
    )
    await emulator.start()
    cell = adapter_cell(emulator, **extra)
    adapter = YaskawaEndpoint(cell, "arm1", speed=SPEED, port=0)
    await adapter.start()
    return Rig(emulator, adapter, cell)


@pytest_asyncio.fixture
async def rig() -> AsyncIterator[Rig]:
    r = await make_rig()
    try:
        yield r
    finally:
        await Peer.abort_all()
        await r.adapter.stop()
        await r.emulator.stop()
