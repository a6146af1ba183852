"""The daemon's own share of a hold (``server/daemon/hold_timing.py``) and how the shell feeds it:
from the start of handling an input to the ``pause`` written, told apart by what the input was
and by whether the pause came with its motion's release; the planner ticks' intervals."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from cospace.deploy import PAPER_CELL
from cospace.protocol import messages as m
from cospace.protocol.commands import Dwell
from cospace.robots.cell import load_cell
from cospace.server.daemon.controller_link import ControllerLink
from cospace.server.daemon.hold_timing import HoldTiming
from cospace.server.daemon.outputs import SendCommand, SendControl, SendTo
from cospace.server.daemon.service import PlannerDaemon


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_input_to_pause_by_kind_and_the_tick_intervals() -> None:
    c = Clock()
    h = HoldTiming(clock=c)
    h.tick()
    c.t += 0.010
    h.tick()  # an input of kind "tick" starts here
    c.t += 0.0004
    h.pause_written("arm1")
    c.t += 0.030  # a stalled loop: the next tick 30 ms after the last
    h.tick()
    h.input("report")
    h.released("arm2")  # a motion of another arm released in this input
    c.t += 0.002
    h.pause_written("arm1")
    h.released("arm1")
    h.input("report")  # a new input: what was released before is not "at release"
    c.t += 0.001
    h.pause_written("arm1")
    h.input("report")
    h.released("arm1")
    c.t += 0.004
    h.pause_written("arm1")  # released and held in the same input
    s = h.summary()
    assert s["pauses"] == {"report": 2, "tick": 1, "client": 0, "at_release": 1}
    assert s["input_to_pause_us"]["tick"]["max"] == 400.0
    assert s["input_to_pause_us"]["report"]["max"] == 2000.0
    assert "client" not in s["input_to_pause_us"]
    assert s["at_release_us"]["max"] == 4000.0
    assert s["tick_interval_ms"]["max"] == 30.4 and s["tick_interval_ms"]["p50"] == 20.2


def test_nothing_measured_says_so() -> None:
    s = HoldTiming().summary()
    assert s["pauses"] == {"report": 0, "tick": 0, "client": 0, "at_release": 0}
    assert s["input_to_pause_us"] == {} and s["at_release_us"] == {}
    assert s["tick_interval_ms"] == {}


class _Link:
    def __init__(self, seen: list[Any]) -> None:
        self.seen = seen

    def send_command(self, command: Any) -> None:
        self.seen.append(("command", command.id))

    def send_control(self, request: Any) -> None:
        self.seen.append(("control", request.op))


def test_the_shell_tells_a_pause_with_its_release_from_a_pause_of_a_moving_arm() -> None:
    seen: list[Any] = []
    d = PlannerDaemon.__new__(PlannerDaemon)  # the shell's carry_out alone, no loop, no socket
    d.links = {"arm1": _Link(seen), "arm2": _Link(seen)}  # type: ignore[dict-item]
    d.connections = {}
    d.hold_timing = HoldTiming()
    d.hold_timing.input("report")
    d.carry_out(
        [
            SendCommand("arm1", Dwell(id="c1", duration=1.0)),
            SendControl("arm1", m.Pause(id="p1")),  # released and held at once
            SendControl("arm2", m.Pause(id="p2")),  # a motion released before
        ]
    )
    assert seen == [("command", "c1"), ("control", "pause"), ("control", "pause")]
    pauses = d.hold_timing.summary()["pauses"]
    assert pauses["at_release"] == 1 and pauses["report"] == 1


@pytest.mark.asyncio
async def test_a_hold_goes_out_before_the_rest_of_its_read_is_handled() -> None:
    """A controller read of several reports: a hold the first one made due is carried out
    before the second is handled, not after the whole read (motion first)."""

    order: list[str] = []

    class _Daemon:
        config: Any = None
        hold_timing = HoldTiming()

        def carry_out(self, outs: list[Any]) -> None:
            order.extend(f"out:{type(o).__name__}" for o in outs)

    d = _Daemon()
    d.config = load_cell(PAPER_CELL)  # type: ignore[assignment]
    link = ControllerLink(d, "arm1", "127.0.0.1", 1)  # type: ignore[arg-type]

    def handle(line: bytes) -> list[Any]:
        order.append(f"line:{line.decode()}")
        if line == b"first":
            return [SendControl("arm1", m.Pause(id="p")), SendTo(1, b"event\n")]
        return [SendTo(1, b"later\n")]

    link._handle_line = handle  # type: ignore[method-assign]
    reader = asyncio.StreamReader()
    reader.feed_data(b"first\nsecond\n")
    reader.feed_eof()
    with pytest.raises(ConnectionError):
        await link._read(reader)
    assert order == [
        "line:first",
        "out:SendControl",
        "line:second",
        "out:SendTo",
        "out:SendTo",
    ]
    assert d.hold_timing.summary()["pauses"]["report"] == 0  # carry_out was this fake's
