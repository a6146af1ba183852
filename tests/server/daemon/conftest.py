"""An in-memory rig for the sans-I/O daemon core: the paper's cell and planner, a journal in
memory, no socket, no event loop, time passed by hand.  Outputs are read back as wire messages.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from cospace.deploy import PAPER_CELL
from cospace.protocol import messages as m
from cospace.protocol.errors import ProtocolError
from cospace.protocol.framing import decode_controller_message, decode_server_message
from cospace.robots.cell import CellConfig, load_cell
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import make_method
from cospace.server.core.planner import Planner
from cospace.server.daemon.daemon_core import DaemonCore
from cospace.server.daemon.journal import Entry, JournalError
from cospace.server.daemon.outputs import (
    CloseClient,
    DaemonOutput,
    JournalEnded,
    JournalTold,
    SendTo,
)
from tests.loops import loop_factories


def pytest_asyncio_loop_factories(
    config: pytest.Config, item: pytest.Item
) -> Mapping[str, Callable[[], asyncio.AbstractEventLoop]]:
    """The few async tests here (the shell's observer queue) run on both loops."""
    return loop_factories(item)


ARM1_SECRET = "arm1-demo-secret"
OBSERVER_SECRET = "observer-demo-secret"


class MemoryJournal:
    """A :class:`~cospace.server.daemon.daemon_core.JournalPort` in memory; ``fail`` makes
    :meth:`accepted` raise as a full disk would."""

    def __init__(self, recovered: Sequence[Entry] = (), previous_clean: bool = True) -> None:
        self.boot = "test-boot"
        self.enabled = True
        self.previous_clean = previous_clean
        self._recovered = list(recovered)
        self.records: list[tuple[str, Any]] = []
        self.fail = False

    def open(self) -> list[Entry]:
        return list(self._recovered)

    def accepted(self, entry: Entry) -> None:
        if self.fail:
            raise JournalError("disk full")
        self.records.append(("acc", entry))

    def released(self, arm: str, cmd: str) -> None:
        self.records.append(("rel", (arm, cmd)))

    def ended(self, arm: str, cmd: str, outcome: str) -> None:
        self.records.append(("end", (arm, cmd, outcome)))

    def open_of(self, arm: str) -> list[Entry]:
        ended = {c for k, v in self.records if k == "end" for (_a, c, _o) in [v]}
        return [e for k, e in self.records if k == "acc" and e.arm == arm and e.cmd not in ended]

    def told(self, entry: Entry) -> None:
        entry.told = True
        self.records.append(("told", entry))


@dataclass
class Rig:
    """The core, its journal, the current time, and every output so far."""

    core: DaemonCore
    journal: MemoryJournal
    t: float = 0.0
    outputs: list[DaemonOutput] = field(default_factory=list)

    def take(self, outs: Iterable[DaemonOutput]) -> list[DaemonOutput]:
        """Keep ``outs`` and carry out their journal records, as the shell does."""
        got = list(outs)
        for o in got:
            if isinstance(o, JournalEnded):
                self.journal.ended(o.arm, o.cmd, o.outcome)
            elif isinstance(o, JournalTold):
                self.journal.told(o.entry)
        self.outputs.extend(got)
        return got

    def connect(self) -> int:
        number, outs = self.core.connect("test-peer", self.t)
        self.take(outs)
        return number

    def send(self, session: int, **msg: Any) -> list[DaemonOutput]:
        line = json.dumps({"v": 1, **msg}).encode()
        return self.take(self.core.receive_line(session, line, self.t))

    def hello(
        self, role: str = "application", arm: str | None = "arm1", credential: str | None = None
    ) -> tuple[int, m.Reply]:
        s = self.connect()
        if credential is None:
            credential = ARM1_SECRET if role == "application" else OBSERVER_SECRET
        args: dict[str, Any] = {"role": role, "credential": credential}
        if arm is not None:
            args["arm"] = arm
        out = self.send(s, id="h", op="hello", **args)
        return s, reply_to(out, s, "h")

    def link_up(self, arm: str, q: Sequence[float] | None = None) -> None:
        """The arm's controller link is up and the arm reported standing at ``q``."""
        self.take(self.core.link_up(arm, self.t))
        if q is not None:
            self.feedback(arm, q)

    def feedback(self, arm: str, q: Sequence[float], seq: int | None = None) -> None:
        self._seq = getattr(self, "_seq", 0) + 1
        n = self._seq if seq is None else seq
        self.take(self.core.feedback(arm, np.asarray(q, dtype=float), n, self.t, n))

    def tick(self, dt: float = 0.0) -> list[DaemonOutput]:
        self.t += dt
        return self.take(self.core.tick(self.t))


def messages(outputs: Iterable[DaemonOutput], session: int) -> list[m.Message]:
    """The wire messages sent to ``session`` in ``outputs``."""
    got: list[m.Message] = []
    for o in outputs:
        if isinstance(o, SendTo) and o.session == session:
            for raw in o.data.splitlines():
                msg = decode_server_message(raw)
                if isinstance(msg, ProtocolError):  # a controller report relayed to observers
                    msg = decode_controller_message(raw)
                assert not isinstance(msg, ProtocolError), (raw, msg)
                got.append(msg)
    return got


def reply_to(outputs: Iterable[DaemonOutput], session: int, re: m.RequestId) -> m.Reply:
    """The one reply to request ``re`` sent to ``session``."""
    replies = [x for x in messages(outputs, session) if isinstance(x, m.Reply) and x.re == re]
    assert len(replies) == 1, messages(outputs, session)
    return replies[0]


def events(outputs: Iterable[DaemonOutput], session: int, kind: str) -> list[m.Message]:
    """Events named ``kind`` sent to ``session``."""
    return [x for x in messages(outputs, session) if getattr(x, "event", None) == kind]


def closed(outputs: Iterable[DaemonOutput], session: int) -> CloseClient | None:
    """The close of ``session`` among ``outputs``, if there is one."""
    for o in outputs:
        if isinstance(o, CloseClient) and o.session == session:
            return o
    return None


@pytest.fixture(scope="session")
def paper_config() -> CellConfig:
    return load_cell(PAPER_CELL)


@pytest.fixture(scope="session")
def paper_model(paper_config: CellConfig) -> CellModel:
    return CellModel(paper_config)


def make_rig(
    config: CellConfig,
    model: CellModel,
    *,
    journal: MemoryJournal | None = None,
    audit: bool = True,
    time_scale: float = 1.0,
) -> Rig:
    journal = journal or MemoryJournal()
    planner = Planner(model, make_method(config.method))
    core = DaemonCore(
        config,
        planner,
        model,
        journal,
        time_scale=time_scale,
        audit_enabled=audit,
        epoch=lambda: 1.0e9,
    )
    rig = Rig(core, journal)
    rig.take(core.start(0.0))
    return rig


@pytest.fixture
def rig(paper_config: CellConfig, paper_model: CellModel) -> Rig:
    return make_rig(paper_config, paper_model)
