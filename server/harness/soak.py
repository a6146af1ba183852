"""``cospace verify soak --minutes M``: applications, observers, hostile clients and controller
faults *together* against a live simulator + daemon on loopback, for ``M`` minutes (issue 13,
item 4).

``cospace sim --start table3`` and ``cospace serve`` run as child processes
(:class:`~cospace.server.harness.hostile.Cell`); the daemon dials each controller through a
:class:`~cospace.server.harness.soak_relay.LinkRelay`.  Four load classes run at once:

- the legitimate load (:mod:`~cospace.server.harness.soak_load`): both arms' applications
  moving through Table 3 in a loop with task markers, arm2's leaving with commands queued
  every ``disconnect_every_s``, three watching and two ``getStatus``-querying observers;
- hostile clients: the attack classes of ``cospace verify hostile``
  (:mod:`~cospace.server.harness.hostile_attacks`, each in a child process) in turn, at a lower
  intensity (:data:`SOAK_ATTACKS`), ``attack_gap_s`` apart;
- controller faults: every ``cut_every_s`` one arm's controller link (alternately) is cut at the
  relay for ``cut_s`` and restored; the daemon must redial;
- sampling: every ``sample_every_s`` the daemon's RSS (``VmRSS``), open fds and loop health
  (asyncio tasks and sessions: SIGUSR1 makes ``cospace serve`` log them,
  :mod:`cospace.server.daemon.health`).

Then the load stops, every accepted command gets ``settle_s`` to end, the clients leave, the fds
get ``settle_s`` to come back, a last sample is taken and both processes stop (SIGTERM).  The
criteria (:func:`criteria`): RSS growth first-to-last < :data:`RSS_BOUND_KB`; fds and tasks back
to their baseline (before any load client connected); no accepted command outstanding; both
arms' applications completed moves; every observer query answered; every cut link reconnected;
0 collisions (the simulator's summary); no traceback or unretrieved task exception in the
daemon's log and exit 0 on SIGTERM; no attacker error.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
import signal
import statistics
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from cospace.clients.client import Client, ClientError, connect
from cospace.robots.cell import load_cell
from cospace.server.daemon.health import parse_health
from cospace.server.harness.hostile import RSS_BOUND_KB, Cell, open_fds, rss_kb, run_attacker
from cospace.server.harness.hostile_attacks import ATTACKS, HOST, Plan
from cospace.server.harness.soak_load import Load
from cospace.server.harness.soak_relay import LinkRelay

SOAK_ATTACKS = Plan(
    flood_clients=1,
    flood_s=3.0,
    idle_sockets=16,
    idle_s=3.0,
    storm_connections=100,
    storm_read_s=1.0,
    non_readers=2,
    non_reader_s=2.0,
    malformed_s=1.0,
)
"""The hostile harness's attacks at a lower intensity (its full run: 3 flooders 20 s, 64 idle
sockets 15 s, 500 connects, 8 non-readers 10 s)."""
SHORT_ATTACKS = dataclasses.replace(
    SOAK_ATTACKS, flood_s=1.0, idle_s=1.0, storm_connections=50, non_reader_s=1.0, malformed_s=0.5
)
"""The same for runs under two minutes (tests): every class runs within about 10 s."""
RECONNECT_TIMEOUT_S = 30.0
"""Wall seconds the daemon has to redial a restored controller link."""


@dataclass(frozen=True)
class SoakPlan:
    """Durations and periods of one soak run (wall s)."""

    minutes: float
    speed: float = 1.0
    sample_every_s: float = 10.0
    cut_every_s: float = 45.0
    cut_s: float = 3.0
    disconnect_every_s: float = 40.0
    attack_gap_s: float = 5.0
    query_every_s: float = 0.5
    settle_s: float = 60.0
    attacks: Plan = SOAK_ATTACKS


def soak_plan(minutes: float, speed: float | None = None) -> SoakPlan:
    """The plan for ``minutes``: under two minutes every period shrinks, so that a short run
    (tests) still cuts links, disconnects, attacks and samples several times."""
    if minutes < 2.0:
        return SoakPlan(
            minutes,
            speed if speed is not None else 6.0,
            sample_every_s=2.0,
            cut_every_s=5.0,
            cut_s=1.0,
            disconnect_every_s=5.0,
            attack_gap_s=0.5,
            settle_s=20.0,
            attacks=SHORT_ATTACKS,
        )
    return SoakPlan(minutes, speed if speed is not None else 1.0)


# ------------------------------------------------------------------------ measurements
@dataclass(frozen=True)
class Sample:
    """One look at the daemon."""

    t_s: float
    rss_kb: int
    fds: int
    tasks: int
    sessions: int


async def sample(cell: Cell, t0: float) -> Sample:
    """SIGUSR1 the daemon, read its health line back; with its RSS and fds."""
    before = len(parse_health(cell.log.read_text(errors="replace")))
    os.kill(cell.pid, signal.SIGUSR1)
    deadline = time.monotonic() + 10.0
    while True:
        health = parse_health(cell.log.read_text(errors="replace"))
        if len(health) > before or time.monotonic() > deadline:
            break
        await asyncio.sleep(0.05)
    if len(health) <= before:
        raise RuntimeError("the daemon logged no loop health within 10 s of SIGUSR1")
    h = health[-1]
    return Sample(
        round(time.monotonic() - t0, 1), rss_kb(cell.pid), open_fds(cell.pid), h.tasks, h.sessions
    )


def slope_per_min(xs: list[float], ys: list[float]) -> float | None:
    """Least-squares slope of ``ys`` over ``xs`` (s), per minute."""
    if len(xs) < 2 or len(set(xs)) < 2:
        return None
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    num = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True))
    den = sum((x - mx) ** 2 for x in xs)
    return round(60.0 * num / den, 3)


def _series(samples: list[Sample], name: str) -> dict[str, Any]:
    """First (load started), last (load gone, settled), max, and the slope under load (every
    sample but the last)."""
    ys = [float(getattr(s, name)) for s in samples]
    loaded = samples[:-1]
    return {
        "first": int(ys[0]),
        "last": int(ys[-1]),
        "max": int(max(ys)),
        "slope_per_min": slope_per_min([s.t_s for s in loaded], ys[: len(loaded)]),
    }


# ------------------------------------------------------------------------ fault loops
async def link_faults(relays: dict[str, LinkRelay], monitor: Client, plan: SoakPlan,
                      stop: asyncio.Event, out: dict[str, Any]) -> None:  # fmt: skip
    """Cut one arm's link (alternately) every ``cut_every_s`` for ``cut_s``; wait for the
    daemon to redial (``monitor``'s ``getStatus``: connected) and time it."""
    arms = sorted(relays)
    k = 0
    while not stop.is_set():
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), plan.cut_every_s)
        if stop.is_set():
            return
        arm = arms[k % len(arms)]
        k += 1
        relays[arm].cut()
        await asyncio.sleep(plan.cut_s)
        relays[arm].restore()
        t0 = time.monotonic()
        while True:
            try:
                status = await monitor.getStatus()
            except (ClientError, ConnectionError, TimeoutError) as err:
                out["monitor_errors"].append(f"{type(err).__name__}: {err}"[:120])
            else:
                if relays[arm].open_pairs and all(a.connected for a in status.arms if a.arm == arm):
                    break
            if time.monotonic() - t0 > RECONNECT_TIMEOUT_S:
                out["not_reconnected"].append(f"{arm} at cut {k}")
                break
            await asyncio.sleep(0.05)
        out["cuts"][arm] = out["cuts"].get(arm, 0) + 1
        out["reconnect_s"].append(round(time.monotonic() - t0, 2))


async def attacks(port: int, credential: str | None, plan: SoakPlan, stop: asyncio.Event,
                  out: dict[str, Any]) -> None:  # fmt: skip
    """The hostile harness's attack classes in turn at ``plan.attacks``, until ``stop``."""
    i = 0
    while not stop.is_set():
        name = ATTACKS[i % len(ATTACKS)]
        i += 1
        res = await run_attacker(name, port, plan.attacks, credential, timeout=120.0)
        row = out["runs"].setdefault(name, {"runs": 0, "closed_silently": 0})
        row["runs"] += 1
        row["closed_silently"] += int(res.get("seen", {}).get("closed_silently", 0))
        if "error" in res:
            out["errors"].append(f"{name}: {res['error']}"[:300])
        if name == "oversized and malformed" and res.get("unanswered"):
            out["errors"].append(f"{name}: unanswered {res['unanswered'][:3]}")
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), plan.attack_gap_s)


async def sampler(cell: Cell, t0: float, every: float, stop: asyncio.Event,
                  samples: list[Sample]) -> None:  # fmt: skip
    """A sample every ``every`` s until ``stop``."""
    while not stop.is_set():
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), every)
        if not stop.is_set():
            samples.append(await sample(cell, t0))


# ------------------------------------------------------------------------------ the run
async def soak_run(cell: str, workdir: Path, plan: SoakPlan) -> dict[str, Any]:
    """Start the cell, run the load for ``plan.minutes``, settle, stop; the report."""
    config = load_cell(cell)
    relays: dict[str, LinkRelay] = {}

    async def relay(arm: str, sim_port: int) -> int:
        relays[arm] = LinkRelay(sim_port)
        return await relays[arm].start()

    live = Cell(cell, workdir, plan.speed, relay=relay)
    t0 = time.monotonic()
    samples: list[Sample] = []
    faults: dict[str, Any] = {
        "cuts": {},
        "reconnect_s": [],
        "not_reconnected": [],
        "monitor_errors": [],
    }
    hostile: dict[str, Any] = {"runs": {}, "errors": []}
    extra: dict[str, Any] = {}
    load = Load(
        config, 0, disconnect_every_s=plan.disconnect_every_s, query_every_s=plan.query_every_s
    )
    try:
        await live.start()
        load.port = live.port
        await _until_running(load, live)
        baseline = await sample(live, t0)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        tasks = await load.start_observers(stop)
        monitor = await load.connect_client("observer", None, "fault-monitor")
        apps = [loop.create_task(load.application(arm, stop)) for arm in ("arm1", "arm2")]
        cred = config.network.observer_credential
        side = [
            loop.create_task(sampler(live, t0, plan.sample_every_s, stop, samples)),
            loop.create_task(link_faults(relays, monitor, plan, stop, faults)),
            loop.create_task(attacks(live.port, cred, plan, stop, hostile)),
        ]
        samples.append(await sample(live, t0))
        t_load = time.monotonic()
        await asyncio.sleep(plan.minutes * 60.0)
        stop.set()
        load_s = time.monotonic() - t_load
        await asyncio.gather(*side, *apps)
        for r in relays.values():
            r.restore()
        await load.settle(plan.settle_s)
        outstanding = [repr(k) for k in load.ledger.outstanding][:5]
        await load.close(tasks + apps)
        deadline = time.monotonic() + plan.settle_s
        while open_fds(live.pid) > baseline.fds and time.monotonic() < deadline:
            await asyncio.sleep(0.2)
        await asyncio.sleep(1.0)  # the daemon's side of the last closes
        samples.append(await sample(live, t0))
        extra.update(load_s=round(load_s, 1), outstanding_keys=outstanding)
    finally:
        for r in relays.values():
            await r.close()
        extra.update(await live.stop())
    log = live.log.read_text(errors="replace")
    report: dict[str, Any] = {
        "cell": config.name,
        "plan": asdict(plan),
        "commands": load.ledger.as_json(),
        "applications": {
            "rounds": dict(load.rounds),
            "task_markers": dict(load.task_markers),
            "disconnects_with_queue": load.disconnects,
        },
        "observers": {
            name: {"events": c.events, "dropped_events": c.dropped}
            for name, c in load.watchers.items()
        }
        | {
            name: {
                "queries_ok": c.queries_ok,
                "queries_failed": c.queries_failed,
                "query_ms_p50": _ms(statistics.median(c.latency_s)) if c.latency_s else None,
                "query_ms_max": _ms(max(c.latency_s)) if c.latency_s else None,
                "links_down_polls": c.links_down_polls,
                "errors": c.errors[:3],
            }
            for name, c in load.queriers.items()
        },
        "hostile": hostile,
        "link_faults": {
            **faults,
            "relay_connections": {a: r.connections for a, r in relays.items()},
            "reconnect_s_max": max(faults["reconnect_s"], default=None),
        },
        "baseline": asdict(baseline) if "load_s" in extra else None,
        "samples": len(samples),
        "rss_kb": _series(samples, "rss_kb") if samples else None,
        "fds": _series(samples, "fds") if samples else None,
        "tasks": _series(samples, "tasks") if samples else None,
        "sessions": _series(samples, "sessions") if samples else None,
        **extra,
        "tracebacks_in_daemon_log": log.count("Traceback"),
        "never_retrieved_in_daemon_log": log.count("never retrieved"),
        "ledger_problems": load.ledger.problems[:5],
        "wall_s": round(time.monotonic() - t0, 1),
    }
    report["problems"] = criteria(report)
    report["ok"] = not report["problems"]
    return report


async def _until_running(load: Load, live: Cell) -> None:
    """Wait until the daemon released its start-up hold (every arm read back)."""
    c = await connect(
        HOST, live.port, role="observer", credential=load.config.network.observer_credential
    )
    try:
        async with asyncio.timeout(30.0):
            while (await c.getStatus()).state != "running":
                await asyncio.sleep(0.1)
    finally:
        await c.close()
    await asyncio.sleep(0.5)  # its session closed on the daemon's side too


def _ms(s: float) -> float:
    return round(s * 1000.0, 2)


def criteria(r: dict[str, Any]) -> list[str]:
    """What the report ``r`` breaks (empty: the soak passed)."""
    problems: list[str] = []
    if r.get("baseline") is None or not r.get("rss_kb"):
        return ["the run did not complete (see the daemon's and simulator's logs)"]
    base = r["baseline"]
    growth = r["rss_kb"]["last"] - base["rss_kb"]
    r["rss_growth_kb"] = growth
    if growth >= RSS_BOUND_KB:
        problems.append(f"daemon RSS grew by {growth} KiB (bound {RSS_BOUND_KB})")
    if r["fds"]["last"] > base["fds"]:
        problems.append(f"daemon fds {base['fds']} at the start, {r['fds']['last']} at the end")
    if r["tasks"]["last"] > base["tasks"]:
        problems.append(
            f"asyncio tasks {base['tasks']} at the start, {r['tasks']['last']} at the end"
        )
    if r["sessions"]["last"] > base["sessions"]:
        problems.append(f"sessions {base['sessions']} at the start, {r['sessions']['last']} after")
    cmds = r["commands"]
    if cmds["outstanding"]:
        problems.append(
            f"{cmds['outstanding']} accepted command(s) never ended: {r.get('outstanding_keys')}"
        )
    for arm, c in cmds["per_arm"].items():
        if c["done"] == 0:
            problems.append(f"{arm}'s application completed no move")
    problems += [f"ledger: {p}" for p in r["ledger_problems"]]
    for name, o in r["observers"].items():
        if name.startswith("watch") and (o["events"] == 0 or o["dropped_events"]):
            problems.append(f"observer {name}: {o['events']} events, {o['dropped_events']} dropped")
        if name.startswith("query") and (o["queries_failed"] or not o["queries_ok"]):
            problems.append(f"observer {name}: {o['queries_failed']} queries failed {o['errors']}")
    if r["applications"]["disconnects_with_queue"] == 0:
        problems.append("no application left with commands queued")
    if not r["link_faults"]["cuts"]:
        problems.append("no controller link was cut")
    if r["link_faults"]["monitor_errors"]:
        problems.append(
            f"fault monitor's getStatus failed: {r['link_faults']['monitor_errors'][:2]}"
        )
    for what in r["link_faults"]["not_reconnected"]:
        problems.append(f"controller link not reconnected within {RECONNECT_TIMEOUT_S:g} s: {what}")
    if not r["hostile"]["runs"]:
        problems.append("no attack ran")
    problems += [f"attacker: {e}" for e in r["hostile"]["errors"]]
    for name, h in r["hostile"]["runs"].items():
        if name in ("idle before hello", "connect storm") and h["closed_silently"]:
            problems.append(f"{name}: {h['closed_silently']} connection(s) closed without reason")
    if r.get("collisions") != 0:
        problems.append(f"collisions: {r.get('collisions')} (the simulator's summary)")
    if r["tracebacks_in_daemon_log"] or r["never_retrieved_in_daemon_log"]:
        problems.append("tracebacks or unretrieved task exceptions in the daemon's log")
    if r.get("daemon_exit") != 0:
        problems.append(f"daemon exited {r.get('daemon_exit')} on SIGTERM")
    return problems


def format_report(r: dict[str, Any]) -> str:
    """The report as a readable table."""
    c = r["commands"]
    lines = [
        f"cell {r['cell']}, {r['plan']['minutes']:g} min at speed {r['plan']['speed']:g}, "
        f"{r['wall_s']} s wall"
    ]
    if r.get("rss_kb"):
        lines += [
            "| daemon | baseline | first | last | max | slope /min under load |",
            "|---|---|---|---|---|---|",
        ]
        for key, base in (
            ("rss_kb", "rss_kb"),
            ("fds", "fds"),
            ("tasks", "tasks"),
            ("sessions", "sessions"),
        ):
            s = r[key]
            b = r["baseline"][base] if r["baseline"] else "-"
            lines.append(
                f"| {key} | {b} | {s['first']} | {s['last']} | {s['max']} | {s['slope_per_min']} |"
            )
    lines.append(
        f"commands: accepted {c['accepted']}, done {c['done']}, failed {c['failed']}, "
        f"outstanding {c['outstanding']}; reasons {c['failure_reasons']}; "
        f"refused at request {c['refused_at_request']}"
    )
    a = r["applications"]
    lines.append(
        f"applications: rounds {a['rounds']}, disconnects with queue {a['disconnects_with_queue']}"
    )
    lf = r["link_faults"]
    lines.append(f"link cuts {lf['cuts']}, reconnect max {lf['reconnect_s_max']} s")
    lines.append(
        "attacks: " + ", ".join(f"{k} ×{v['runs']}" for k, v in r["hostile"]["runs"].items())
    )
    lines.append(
        f"collisions {r.get('collisions')}, tracebacks {r['tracebacks_in_daemon_log']}, "
        f"daemon exit {r.get('daemon_exit')}"
    )
    lines += [f"  problem: {p}" for p in r["problems"]]
    lines.append("ok" if r["ok"] else "FAILED")
    return "\n".join(lines)
