"""The shell's order of carrying out a batch (``PlannerDaemon.carry_out``): controller commands
before any client bytes of the batch, one write per client, bytes before the journal record
that says they were sent."""

from __future__ import annotations

from typing import Any

from cospace.protocol.commands import Dwell
from cospace.protocol.planner_events import Held
from cospace.robots.cell import CellConfig
from cospace.server.core.actions import Hold, Notify
from cospace.server.core.cell_model import CellModel
from cospace.server.daemon.hold_timing import HoldTiming
from cospace.server.daemon.outputs import JournalEnded, SendCommand, SendControl, SendTo
from cospace.server.daemon.service import PlannerDaemon
from tests.server.daemon.conftest import make_rig


class _Log:
    def __init__(self) -> None:
        self.seen: list[tuple[str, Any]] = []


class _Link:
    def __init__(self, log: _Log) -> None:
        self.log = log

    def send_command(self, command: Any) -> None:
        self.log.seen.append(("command", command.id))


class _Conn:
    def __init__(self, log: _Log, n: int) -> None:
        self.log, self.n = log, n

    def send_bytes(self, data: bytes) -> None:
        self.log.seen.append(("write", (self.n, data)))


class _Journal:
    def __init__(self, log: _Log) -> None:
        self.log = log

    def ended(self, arm: str, cmd: str, outcome: str) -> None:
        self.log.seen.append(("journal", cmd))


def test_commands_first_one_write_per_client_bytes_before_the_journal() -> None:
    log = _Log()
    d = PlannerDaemon.__new__(PlannerDaemon)  # the shell's carry_out alone, no loop, no socket
    d.links = {"arm1": _Link(log)}  # type: ignore[dict-item]
    d.connections = {1: _Conn(log, 1), 2: _Conn(log, 2)}  # type: ignore[dict-item]
    d.journal = _Journal(log)  # type: ignore[assignment]
    d.hold_timing = HoldTiming()
    d.carry_out(
        [
            SendTo(1, b"ok\n"),
            SendTo(2, b"obs\n"),
            SendTo(1, b"accepted\n"),
            SendCommand("arm1", Dwell(id="c1", duration=1.0)),
            SendTo(1, b"done\n"),
            JournalEnded("arm1", "c1", "done"),
        ]
    )
    assert log.seen == [
        ("command", "c1"),
        ("write", (1, b"ok\naccepted\ndone\n")),
        ("write", (2, b"obs\n")),
        ("journal", "c1"),
    ]


def test_the_core_hands_a_hold_to_the_shell_before_it_encodes_the_events_of_the_call(
    paper_config: CellConfig, paper_model: CellModel
) -> None:
    """``DaemonCore.urgent``: a hold (or release) of a call is written before any event of the
    same call is turned into bytes, even an event the planner listed before it; without the
    sink, the outputs list it first."""
    rig = make_rig(paper_config, paper_model, audit=False)
    session, reply = rig.hello()  # arm1's application: the events below are for it
    assert reply.code == "OK"
    acts = [
        Notify("arm1", Held("c1", "test")),
        Hold("arm1", "test"),
        Notify("arm1", Held("c1", "x")),
    ]
    before = len(rig.core._out)
    sent: list[tuple[str, int]] = []
    rig.core.urgent = lambda out: sent.append((type(out).__name__, len(rig.core._out)))
    rig.core.apply(acts)
    assert sent == [("SendControl", before)]  # nothing of this call encoded yet
    events = [o for o in rig.core._out[before:] if isinstance(o, SendTo)]
    assert len(events) == 2 and all(o.session == session for o in events)
    rig.core.urgent = None
    rig.core._out.clear()
    rig.core.apply(acts)
    kinds = [type(o).__name__ for o in rig.core._out if isinstance(o, SendControl | SendTo)]
    assert kinds == ["SendControl", "SendTo", "SendTo"]


def test_a_release_handed_to_the_shell_at_once_is_already_in_the_journal(
    paper_config: CellConfig, paper_model: CellModel
) -> None:
    """With ``DaemonCore.urgent`` a release reaches the socket during the core's call; the
    journal's release record is still written before it (a crash in between reports the
    command as released, never a command sent but recorded as queued)."""
    rig = make_rig(paper_config, paper_model, audit=False)
    rig.link_up("arm1", [0.0] * 6)
    rig.link_up("arm2", [0.0] * 6)
    rig.tick(0.01)
    session, _ = rig.hello()
    recorded: list[bool] = []

    def sink(out: SendCommand | SendControl) -> None:
        if isinstance(out, SendCommand):
            recorded.append(any(k == "rel" for k, _ in rig.journal.records))

    rig.core.urgent = sink
    move = {"op": "movePTPJointAbs", "jointPoints": [0.2, 0.0, 0.0, 0.0, 0.0, 0.0]}
    out = rig.send(session, id="m1", **move)
    assert recorded == [True]
    assert not [o for o in out if isinstance(o, SendCommand)]  # it went to the sink instead
