"""The observers' line queue (motion first): a bounded slice of observer work per loop turn, round
robin over connections, and whatever a slice made ready runs before the next slice.

The last is what the daemon's relay latency rests on: an application's line that arrives while
observers' queries are being answered waits for the rest of one slice, never for the queries
of every observer (``cospace bench latency``).
"""

from __future__ import annotations

import asyncio

import pytest

from cospace.protocol.errors import LineTooLong
from cospace.server.daemon.observer_queue import ObserverQueue

pytestmark = pytest.mark.asyncio


class FakeClock:
    """Wall seconds that advance only when a handler says its work took time."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def recorder(
    name: str, log: list[str], clock: FakeClock, cost_s: float
) -> tuple[list[bytes | LineTooLong], object]:
    lines: list[bytes | LineTooLong] = [f"{name}{i}".encode() for i in range(4)]

    def handle(item: bytes | LineTooLong) -> bool:
        assert isinstance(item, bytes)
        log.append(item.decode())
        clock.t += cost_s
        return True

    return lines, handle


async def test_a_turn_goes_round_robin_until_its_slice_is_spent() -> None:
    clock = FakeClock()
    q = ObserverQueue(slice_s=100e-6, clock=clock)
    log: list[str] = []
    turns: list[list[str]] = []
    readers = []
    for name in "abc":
        lines, handle = recorder(name, log, clock, 40e-6)
        readers.append(asyncio.ensure_future(q.handle(lines, handle)))  # type: ignore[arg-type]

    async def watch() -> None:
        seen = 0
        while len(log) < 12:
            await asyncio.sleep(0)
            if len(log) > seen:
                turns.append(log[seen:])
                seen = len(log)

    await asyncio.wait_for(asyncio.gather(watch(), *readers), 5.0)
    # 40 us a line, 100 us a slice: the third line of a turn spends it (one line in hand)
    assert turns == [["a0", "b0", "c0"], ["a1", "b1", "c1"], ["a2", "b2", "c2"], ["a3", "b3", "c3"]]
    assert len(q) == 0
    await q.close()


@pytest.mark.parametrize("hops", [1, 2])
async def test_what_a_slice_made_ready_runs_before_the_next_slice(hops: int) -> None:
    """A callback scheduled during a slice stands for a socket read that became ready then
    (``hops`` 2: the read's callback wakes the reading task, as a stream does): the task it
    wakes runs before the queue's next slice.  With one turn between slices instead of two,
    the two-hop case would run only after a second slice."""
    clock = FakeClock()
    q = ObserverQueue(slice_s=50e-6, clock=clock)
    loop = asyncio.get_running_loop()
    handled: list[str] = []
    woken: asyncio.Future[None] = loop.create_future()
    handled_when_woken: list[int] = []

    def wake() -> None:
        if not woken.done():
            woken.set_result(None)

    def handle(item: bytes | LineTooLong) -> bool:
        assert isinstance(item, bytes)
        handled.append(item.decode())
        clock.t += 20e-6
        if item == b"o0":  # an application's bytes arrive during the first slice
            if hops == 1:
                wake()
            else:
                loop.call_soon(wake)
        return True

    async def application() -> None:
        await woken
        handled_when_woken.append(len(handled))

    app = loop.create_task(application())
    obs = [q.handle([f"{n}{i}".encode() for i in range(10)], handle) for n in "opq"]
    await asyncio.wait_for(asyncio.gather(app, *obs), 5.0)
    first_slice = 3  # 20 us a line, 50 us a slice
    assert handled_when_woken == [first_slice], handled
    await q.close()


async def test_a_closed_connection_loses_its_lines_and_the_others_go_on() -> None:
    q = ObserverQueue(slice_s=1.0)
    handled: list[bytes] = []

    def closing(item: bytes | LineTooLong) -> bool:
        assert isinstance(item, bytes)
        handled.append(item)
        return False  # e.g. its first line was a line too long: the core closed it

    def normal(item: bytes | LineTooLong) -> bool:
        assert isinstance(item, bytes)
        handled.append(item)
        return True

    await asyncio.wait_for(
        asyncio.gather(q.handle([b"x0", b"x1", b"x2"], closing), q.handle([b"y0", b"y1"], normal)),
        5.0,
    )
    assert handled == [b"x0", b"y0", b"y1"]


async def test_a_cancelled_reader_drops_its_lines_and_close_releases_the_rest() -> None:
    q = ObserverQueue(slice_s=1e-9)  # one line a turn
    handled: list[bytes] = []

    def handle(item: bytes | LineTooLong) -> bool:
        assert isinstance(item, bytes)
        handled.append(item)
        return True

    gone = asyncio.ensure_future(q.handle([b"g%d" % i for i in range(100)], handle))
    stays = asyncio.ensure_future(q.handle([b"s%d" % i for i in range(100)], handle))
    for _ in range(6):
        await asyncio.sleep(0)
    gone.cancel()
    with pytest.raises(asyncio.CancelledError):
        await gone
    for _ in range(10):
        await asyncio.sleep(0)
    n_gone = sum(1 for h in handled if h.startswith(b"g"))
    assert 0 < n_gone < 10, handled
    await q.close()  # the daemon stopping: a reader still waiting is let go
    await asyncio.wait_for(stays, 1.0)
    assert sum(1 for h in handled if h.startswith(b"g")) == n_gone
    assert sum(1 for h in handled if h.startswith(b"s")) < 100


async def test_a_handler_that_raises_costs_only_its_own_lines(
    caplog: pytest.LogCaptureFixture,
) -> None:
    q = ObserverQueue(slice_s=1.0)
    handled: list[bytes] = []

    def broken(item: bytes | LineTooLong) -> bool:
        raise RuntimeError("a bug in handling one line")

    def normal(item: bytes | LineTooLong) -> bool:
        assert isinstance(item, bytes)
        handled.append(item)
        return True

    await asyncio.wait_for(
        asyncio.gather(q.handle([b"x0", b"x1"], broken), q.handle([b"y0", b"y1"], normal)), 5.0
    )
    assert handled == [b"y0", b"y1"]
    assert "observer line failed" in caplog.text
    await asyncio.wait_for(q.handle([b"y2"], normal), 5.0)  # the queue's task still works
    assert handled[-1] == b"y2"
    await q.close()
