"""Writes on a controller link the controller has reset: a command fails (as one that found no
link), a control is logged, and neither raises into the daemon's ``carry_out`` (under uvloop a
write on a reset transport raises ``RuntimeError``; the ticker would die of it)."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from cospace.deploy import PAPER_CELL
from cospace.protocol import messages as m
from cospace.protocol.commands import Dwell
from cospace.robots.cell import load_cell
from cospace.server.daemon.controller_link import ControllerLink


class _ResetWriter:
    """A StreamWriter whose peer reset the connection: uvloop's behaviour on write."""

    def __init__(self, closing: bool) -> None:
        self.closing = closing

    def is_closing(self) -> bool:
        return self.closing

    def write(self, data: bytes) -> None:
        raise RuntimeError("unable to perform operation on <TCPTransport closed=True>")


class _Daemon:
    def __init__(self) -> None:
        self.config = load_cell(PAPER_CELL)
        self.out: list[Any] = []
        self.refused: list[tuple[str, str, str]] = []
        self.core = self

    def now(self) -> float:
        return 1.0

    def carry_out(self, outs: list[Any]) -> None:
        self.out.extend(outs)

    def command_refused(self, arm: str, cmd_id: str, reason: str, now: float) -> list[Any]:
        self.refused.append((arm, cmd_id, reason))
        return []


@pytest.mark.asyncio
@pytest.mark.parametrize("closing", [False, True], ids=["write raises", "is closing"])
async def test_a_reset_connection_fails_the_command_and_raises_nothing(closing: bool) -> None:
    d = _Daemon()
    link = ControllerLink(d, "arm1", "127.0.0.1", 1)  # type: ignore[arg-type]
    link.connected = True
    link._writer = _ResetWriter(closing)  # type: ignore[assignment]
    link.send_command(Dwell(id="c1", duration=1.0))
    link.send_control(m.Pause(id="p1"))
    await asyncio.sleep(0)  # the refusal is carried out on the next turn
    assert d.refused == [("arm1", "c1", "controller not connected")]
    assert not link._pending and not link._sent_at and "c1" not in link._released
    with pytest.raises(ConnectionError):
        await link.request(m.GetState(id="s1"))
