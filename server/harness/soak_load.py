"""The legitimate load of ``cospace verify soak`` (:mod:`cospace.server.harness.soak`): both
arms' applications, watching and querying observers, and the ledger of every accepted command.

- **Applications**: one per arm moves through Table 3 in a loop, one round per task
  (``taskBegin`` / ``taskEnd`` markers), one move in flight at a time; every accepted move is
  entered in the :class:`Ledger` and followed to its end (``done``, or ``failed`` / ``rejected``
  with a reason).  arm2's application also *leaves with commands queued*: every
  ``disconnect_every_s`` it queues three moves, waits for the first to start and closes its
  socket; the ends of those commands are taken from the all-arms watcher (its own waiters died
  with it), and a new arm2 application connects once all of them ended.
- **Watchers**: observers reading events (one for all arms, one per arm), counting them.
- **Queriers**: observers asking ``getStatus`` every ``query_every_s``, timing the answers.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from cospace.clients.client import (
    Client,
    ClientError,
    CommandFailed,
    CommandOutcomeUnknown,
    CommandRefused,
    connect,
)
from cospace.clients.scenarios.table3 import TABLE3
from cospace.protocol import messages as m
from cospace.robots.cell import CellConfig
from cospace.server.harness.hostile_attacks import HOST
from cospace.server.harness.tcp_faults import pose

Key = tuple[str, int, Any]
"""(arm, application incarnation, command id): a reconnected application numbers its commands
from the start again."""
END_TIMEOUT_S = 60.0
"""Wall seconds a move may take from acceptance to its end before the mover goes on (the
command stays in the ledger, outstanding until it ends)."""
CONNECT_TIMEOUT_S = 30.0


@dataclass
class Ledger:
    """Every accepted command and how it ended."""

    accepted: dict[Key, str] = field(default_factory=dict)
    ended: dict[Key, str] = field(default_factory=dict)
    """``done``, or ``failed: <reason>``."""
    refused: Counter[str] = field(default_factory=Counter)
    """Requests refused at submission (never accepted), by code."""
    problems: list[str] = field(default_factory=list)

    def end(self, key: Key, outcome: str) -> None:
        """Record ``key``'s end (the first one counts; a second end is a problem)."""
        if key in self.ended:
            if self.ended[key] != outcome:
                self.problems.append(f"{key}: ended twice ({self.ended[key]}, {outcome})"[:200])
            return
        self.ended[key] = outcome

    @property
    def outstanding(self) -> list[Key]:
        """Accepted commands with no end yet."""
        return [k for k in self.accepted if k not in self.ended]

    def as_json(self) -> dict[str, Any]:
        done = [k for k, v in self.ended.items() if v == "done"]
        reasons = Counter(_short(v) for v in self.ended.values() if v != "done")
        per_arm = {
            arm: {
                "accepted": sum(k[0] == arm for k in self.accepted),
                "done": sum(k[0] == arm for k in done),
            }
            for arm in TABLE3
        }
        return {
            "accepted": len(self.accepted),
            "ended": len(self.ended),
            "done": len(done),
            "failed": len(self.ended) - len(done),
            "outstanding": len(self.outstanding),
            "per_arm": per_arm,
            "failure_reasons": dict(reasons.most_common(8)),
            "refused_at_request": dict(self.refused),
        }


def _short(outcome: str) -> str:
    for key in ("controller link lost", "application disconnected", "not_connected"):
        if key in outcome:
            return key
    return outcome[:80]


@dataclass
class Counts:
    """What one observer saw."""

    events: int = 0
    queries_ok: int = 0
    queries_failed: int = 0
    latency_s: list[float] = field(default_factory=list)
    links_down_polls: int = 0
    dropped: int = 0
    """Events the client dropped (its stream full: the watcher fell behind)."""
    errors: list[str] = field(default_factory=list)


class Load:
    """The applications and observers of one soak run against the daemon on ``port``."""

    def __init__(self, config: CellConfig, port: int, *, disconnect_every_s: float,
                 query_every_s: float) -> None:  # fmt: skip
        self.config = config
        self.port = port
        self.disconnect_every_s = disconnect_every_s
        self.query_every_s = query_every_s
        self.ledger = Ledger()
        self.events: list[tuple[float, m.EventBase]] = []
        """Everything the all-arms watcher saw, in order (the ends of a departed app's work)."""
        self.watchers: dict[str, Counts] = {}
        self.queriers: dict[str, Counts] = {}
        self.rounds: Counter[str] = Counter()
        self.task_markers: Counter[str] = Counter()
        self.disconnects = 0
        self.incarnations: Counter[str] = Counter()
        self._clients: list[Client] = []
        self._trackers: set[asyncio.Task[None]] = set()
        self.last_status: m.PlannerStatus | None = None

    # ------------------------------------------------------------------ connections
    async def connect_client(self, role: m.Role, arm: str | None, name: str) -> Client:
        net = self.config.network
        cred = net.observer_credential if role == "observer" else net.credentials.get(arm or "")
        async with asyncio.timeout(CONNECT_TIMEOUT_S):
            while True:  # an arm's previous application may still be leaving: retry
                try:
                    c = await connect(
                        HOST,
                        self.port,
                        role=role,
                        arm=arm,
                        credential=cred,
                        client=f"verify-soak-{name}",
                    )
                except (ClientError, ConnectionError, OSError):
                    await asyncio.sleep(0.2)
                    continue
                self._clients.append(c)
                return c

    async def start_observers(self, stop: asyncio.Event) -> list[asyncio.Task[None]]:
        """Connect the watchers and queriers; their tasks (they run until ``stop``)."""
        loop = asyncio.get_running_loop()
        tasks = []
        for name, arm in (("watch-all", None), ("watch-arm1", "arm1"), ("watch-arm2", "arm2")):
            self.watchers[name] = Counts()
            c = await self.connect_client("observer", arm, name)
            tasks.append(loop.create_task(self._watch(c, self.watchers[name], arm is None)))
        for name in ("query-1", "query-2"):
            self.queriers[name] = Counts()
            c = await self.connect_client("observer", None, name)
            tasks.append(loop.create_task(self._query(c, self.queriers[name], stop)))
        return tasks

    async def _watch(self, c: Client, counts: Counts, keep: bool) -> None:
        async for ev in c.events(backlog=False, maxlen=100_000):
            counts.events += 1
            counts.dropped = c.dropped_events
            if keep:
                self.events.append((time.monotonic(), ev))

    async def _query(self, c: Client, counts: Counts, stop: asyncio.Event) -> None:
        while not stop.is_set():
            t0 = time.monotonic()
            try:
                status = await c.getStatus()
            except (ClientError, ConnectionError, TimeoutError) as err:
                counts.queries_failed += 1
                counts.errors.append(f"{type(err).__name__}: {err}"[:120])
            else:
                counts.queries_ok += 1
                counts.latency_s.append(time.monotonic() - t0)
                self.last_status = status
                if not all(a.connected for a in status.arms):
                    counts.links_down_polls += 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), self.query_every_s)

    # ------------------------------------------------------------------ applications
    def _accept(self, app: Client, arm: str, cid: Any) -> Key:
        key = (arm, self.incarnations[arm], cid)
        self.ledger.accepted[key] = "move"
        t = asyncio.get_running_loop().create_task(self._track(app, key))
        self._trackers.add(t)
        t.add_done_callback(self._trackers.discard)
        return key

    async def _track(self, app: Client, key: Key) -> None:
        try:
            await app.wait_done(key[2])
            self.ledger.end(key, "done")
        except CommandFailed as err:
            self.ledger.end(key, f"failed: {err.code}: {err.reason}")
        except CommandOutcomeUnknown:
            pass  # the application left: the all-arms watcher has the end (_resolve)

    async def _move(self, app: Client, arm: str, label: str) -> Key | None:
        try:
            cid = await app.movePTPCartesianAbs(pose(arm, label))
        except ClientError as err:  # refused at submission, e.g. not_connected during a cut
            self.ledger.refused[getattr(err, "code", type(err).__name__)] += 1
            return None
        return self._accept(app, arm, cid)

    async def _wait_end(self, key: Key, timeout: float = END_TIMEOUT_S) -> bool:
        deadline = time.monotonic() + timeout
        while key not in self.ledger.ended:
            if time.monotonic() > deadline:
                return False
            await asyncio.sleep(0.02)
        return True

    async def application(self, arm: str, stop: asyncio.Event) -> None:
        """``arm``'s application until ``stop`` (it finishes its current move)."""
        labels = [lab for lab, _p in TABLE3[arm]]
        labels = [*labels[1:], labels[0]]  # the arm starts at the first
        app = await self.connect_client("application", arm, f"app-{arm}")
        left_at = time.monotonic()
        i = 0
        while not stop.is_set():
            if arm == "arm2" and time.monotonic() - left_at >= self.disconnect_every_s:
                app = await self._leave_with_queue(app, arm, labels, i)
                i += 3
                left_at = time.monotonic()
                continue
            self.rounds[arm] += 1
            task = f"soak-{arm}-{self.rounds[arm]}"
            try:
                await self._marker(app, arm, app.taskBegin, task)
                for _ in range(len(labels)):
                    if stop.is_set():
                        break
                    key = await self._move(app, arm, labels[i % len(labels)])
                    i += 1
                    if key is None or not await self._wait_end(key):
                        await asyncio.sleep(0.3)
                    elif self.ledger.ended[key] != "done":
                        await asyncio.sleep(0.3)  # e.g. its link was cut: try the next
                await self._marker(app, arm, app.taskEnd, task)
            except (ClientError, ConnectionError) as err:
                self.ledger.problems.append(f"{arm} application: {type(err).__name__}: {err}")
                return

    async def _marker(self, app: Client, arm: str, send: Callable[[str], Awaitable[object]],
                      task: str) -> None:  # fmt: skip
        """A task marker; refused (``not_connected`` while the link is cut): counted, retried
        for up to :data:`END_TIMEOUT_S` s, then left out."""
        deadline = time.monotonic() + END_TIMEOUT_S
        while True:
            try:
                await send(task)
            except CommandRefused as err:
                self.ledger.refused[err.code] += 1
                if time.monotonic() > deadline:
                    self.ledger.problems.append(f"{arm}: task marker refused: {err}"[:200])
                    return
                await asyncio.sleep(0.3)
                continue
            self.task_markers[arm] += 1
            return

    async def _leave_with_queue(self, app: Client, arm: str, labels: list[str],
                                i: int) -> Client:  # fmt: skip
        """Queue three moves, close once the first started; resolve them; a new application."""
        mark = len(self.events)
        keys = [
            k for j in range(3) if (k := await self._move(app, arm, labels[(i + j) % len(labels)]))
        ]
        if keys:
            with contextlib.suppress(TimeoutError):
                await self._seen(mark, "started", keys[0], 10.0)
        await app.close()
        self.disconnects += 1
        for key in keys:
            if key not in self.ledger.ended:
                with contextlib.suppress(TimeoutError):
                    await self._seen(mark, ("done", "failed", "rejected"), key, END_TIMEOUT_S)
        self.incarnations[arm] += 1
        return await self.connect_client("application", arm, f"app-{arm}")

    async def _seen(self, mark: int, kinds: str | tuple[str, ...], key: Key,
                    timeout: float) -> None:  # fmt: skip
        """Wait until the all-arms watcher saw an event of ``kinds`` for ``key`` (after
        ``mark``); an end is entered in the ledger."""
        kinds = (kinds,) if isinstance(kinds, str) else kinds
        async with asyncio.timeout(timeout):
            while True:
                for _t, ev in self.events[mark:]:
                    kind, cmd = getattr(ev, "event", None), getattr(ev, "cmd", None)
                    if kind in kinds and ev.arm == key[0] and cmd == key[2]:
                        if isinstance(ev, m.DoneEvent):
                            self.ledger.end(key, "done")
                        elif isinstance(ev, m.FailedEvent | m.RejectedEvent):
                            self.ledger.end(key, f"failed: {ev.code}: {ev.reason}")
                        return
                await asyncio.sleep(0.02)

    # ------------------------------------------------------------------ the end
    async def settle(self, timeout: float) -> None:
        """Wait (at most ``timeout`` s) until every accepted command ended."""
        deadline = time.monotonic() + timeout
        while self.ledger.outstanding and time.monotonic() < deadline:
            await asyncio.sleep(0.1)

    async def close(self, tasks: list[asyncio.Task[None]]) -> None:
        """Close every client and end every task of the load."""
        for c in self._clients:
            await c.close()
        for t in [*tasks, *self._trackers]:
            t.cancel()
        for t in [*tasks, *self._trackers]:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
