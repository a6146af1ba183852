"""The fault matrix over TCP (``cospace verify tcp``): faults of sockets and processes.

Three faults, each run against the emulated controllers (:class:`~cospace.sim_backend.mli_server.
SimServer`, MuJoCo ground truth) and the planner daemon over loopback sockets, with two
applications streaming Table 3 moves (``cospace.clients.client``):

- **link cut**: the daemon's connection to arm1's controller is cut mid-motion (the controller
  side closes it; the arm goes on moving) and restored (the daemon redials);
- **app disconnect**: arm1's application disconnects with commands queued behind a motion in
  flight;
- **SIGKILL**: ``cospace serve`` (a subprocess, with a command journal and an audit log) is
  killed with SIGKILL mid-motion and started again; ``cospace sim`` runs as a subprocess too.

Per run: the commands accepted, done and failed (with reasons), *lost* (accepted, never done
nor failed, as seen by the applications and observers; the promise: 0), ground-truth
collisions (the simulator's summary; the promise: 0), and the time from the fault to the
planner holding releases (wall seconds):

- link cut: from closing the connection to the ``controller_failed`` fault an observer gets
  (the arm's position is unknown from then on, which holds every release);
- app disconnect: from the application closing its socket to the last of its queued commands
  failed (none of them can be released any more);
- SIGKILL: 0 by construction (a dead daemon releases nothing, and a new one holds from its first
  instant until every arm is read back); the run reports instead the *recovery* time, from
  starting the new daemon to it releasing again (every arm read back standing), and checks,
  from the audit log, that every arm was read back before the first release.

Each run also checks its own promises and lists what it found wrong in ``problems``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import statistics
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cospace.clients.client import (
    Client,
    CommandFailed,
    CommandOutcomeUnknown,
    ConnectionLost,
    connect,
)
from cospace.clients.scenarios.table3 import TABLE3
from cospace.protocol import messages as m
from cospace.protocol.codes import STATE_RECOVERING
from cospace.robots.cell import CellConfig, load_cell
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core.cell_model import CellModel
from cospace.server.daemon.service import PlannerDaemon
from cospace.sim_backend.mli_server import SimServer, solve_start_q

FloatArray = npt.NDArray[np.float64]
Key = tuple[int, str, Any]
"""(daemon run, arm, command id as the application sent it): a restarted daemon's sessions
number their commands from the start again, so ids alone repeat across runs."""

TIMEOUT_S = 30.0
"""Wall seconds any single wait of a run may take."""
FAULTS = (
    "link cut mid-motion, restored",
    "app disconnect, commands queued",
    "daemon SIGKILL",
    "daemon SIGKILL while an arm is held (guarded)",
)


@dataclass
class TcpRun:
    """What one run of one fault measured (times in wall seconds)."""

    fault: str
    accepted: set[Key] = field(default_factory=set)
    done: set[Key] = field(default_factory=set)
    failed: dict[Key, str] = field(default_factory=dict)
    collisions: int = 0
    hold_s: float | None = None
    recovery_s: float | None = None
    problems: list[str] = field(default_factory=list)
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def lost(self) -> set[Key]:
        """Accepted commands that neither ended done nor failed."""
        return self.accepted - self.done - set(self.failed)


@dataclass
class TcpRow:
    """One fault over its runs."""

    fault: str
    runs: int = 0
    accepted: int = 0
    done: int = 0
    failed: int = 0
    lost: int = 0
    collisions: int = 0
    holds: list[float] = field(default_factory=list)
    recoveries: list[float] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    def add(self, run: TcpRun) -> None:
        """Count one run."""
        self.runs += 1
        self.accepted += len(run.accepted)
        self.done += len(run.done & run.accepted)
        self.failed += len(set(run.failed) & run.accepted)
        self.lost += len(run.lost)
        self.collisions += run.collisions
        if run.hold_s is not None:
            self.holds.append(run.hold_s)
        if run.recovery_s is not None:
            self.recoveries.append(run.recovery_s)
        self.reasons += sorted({_short(r) for r in run.failed.values()})
        self.problems += run.problems

    def as_json(self) -> dict[str, Any]:
        """The row as JSON (s)."""
        return {
            "fault": self.fault,
            "runs": self.runs,
            "accepted": self.accepted,
            "done": self.done,
            "failed": self.failed,
            "lost": self.lost,
            "collisions": self.collisions,
            "hold_worst_s": _r(max(self.holds) if self.holds else None),
            "hold_median_s": _r(statistics.median(self.holds) if self.holds else None),
            "recovery_worst_s": _r(max(self.recoveries) if self.recoveries else None),
            "failure_reasons": sorted(set(self.reasons)),
            "problems": self.problems,
        }


def _r(v: float | None) -> float | None:
    return None if v is None else round(v, 4)


def _short(reason: str) -> str:
    """A failure reason without its specifics (for the table)."""
    for key in ("daemon_restarted", "controller link lost", "application disconnected"):
        if key in reason:
            return key
    return reason[:60]


def pose(arm: str, label: str) -> FloatArray:
    """``X_WT`` (4x4, m) of Table 3 pose ``label`` of ``arm``."""
    for lab, p in TABLE3[arm]:
        if lab == label:
            return tool_pose_mm_deg(*p)
    raise KeyError(label)


def start_q(config: CellConfig) -> dict[str, FloatArray]:
    """Both arms at their first Table 3 pose (as ``cospace sim --start table3``)."""
    return {arm: solve_start_q(config, arm, pose(arm, TABLE3[arm][0][0])) for arm in TABLE3}


# ----------------------------------------------------------------------- applications
class Apps:
    """Application and observer clients of one daemon, tracking every command's outcome."""

    def __init__(self, run: TcpRun, epoch: int = 0) -> None:
        self.run = run
        self.epoch = epoch
        """Which daemon run these clients talk to (0, then 1 after a restart)."""
        self.clients: list[Client] = []
        self.waiters: list[asyncio.Task[None]] = []
        self.events: list[tuple[float, m.EventBase]] = []
        self._pumps: list[asyncio.Task[None]] = []

    async def connect(self, port: int, config: CellConfig, arm: str | None, role: m.Role) -> Client:
        net = config.network
        cred = net.credentials.get(arm) if role == "application" and arm else None
        if role == "observer":
            cred = net.observer_credential
        c = await connect(
            "127.0.0.1", port, role=role, arm=arm, credential=cred, client="verify-tcp"
        )
        self.clients.append(c)
        if role == "observer":
            self._pumps.append(asyncio.get_running_loop().create_task(self._pump(c)))
        return c

    async def _pump(self, c: Client) -> None:
        async for ev in c.events(backlog=True, maxlen=100_000):
            self.events.append((time.monotonic(), ev))

    async def wait_event(self, pred: Callable[[m.EventBase], bool], timeout: float) -> float:
        """Wall time of the first observed event satisfying ``pred`` (waits for it)."""
        async with asyncio.timeout(timeout):
            while True:
                for t, ev in self.events:
                    if pred(ev):
                        return t
                await asyncio.sleep(0.002)

    async def queue(self, app: Client, labels: list[str]) -> list[Any]:
        """Send moves to Table 3 poses; track each accepted one's outcome."""
        arm = app.arm or ""
        ids = []
        for lab in labels:
            ids.append(self.track(app, await app.movePTPCartesianAbs(pose(arm, lab))))
        return ids

    def track(self, app: Client, cid: Any) -> Any:
        """Count command ``cid`` of ``app`` as accepted and follow its outcome; returns it."""
        self.run.accepted.add((self.epoch, app.arm or "", cid))
        self.waiters.append(asyncio.get_running_loop().create_task(self._track(app, cid)))
        return cid

    async def _track(self, app: Client, cid: Any) -> None:
        key = (self.epoch, app.arm or "", cid)
        try:
            await app.wait_done(cid, timeout=TIMEOUT_S)
            self.run.done.add(key)
        except CommandFailed as err:
            self.run.failed[key] = err.reason
        except CommandOutcomeUnknown:
            pass  # the planner must report it another way (after a restart: recovered)
        except TimeoutError:
            self.run.problems.append(f"{key}: no outcome within {TIMEOUT_S} s")

    async def settle(self) -> None:
        """Wait for every tracked command's outcome."""
        if self.waiters:
            await asyncio.gather(*self.waiters)

    async def close(self) -> None:
        for t in self._pumps:
            t.cancel()
        for c in self.clients:
            await c.close()
        for t in self.waiters:
            t.cancel()
        for t in [*self._pumps, *self.waiters]:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t


def _is(kind: str, arm: str | None = None, **fields: Any) -> Callable[[m.EventBase], bool]:
    def pred(e: m.EventBase) -> bool:
        if getattr(e, "event", None) != kind or (arm is not None and e.arm != arm):
            return False
        return all(getattr(e, k, None) == v for k, v in fields.items())

    return pred


# ------------------------------------------------------------- in-process: link, app
async def _in_process(
    config: CellConfig,
    cell: CellModel,
    speed: float,
    body: Callable[[SimServer, PlannerDaemon, Apps], Awaitable[None]],
    run: TcpRun,
) -> TcpRun:
    sim = SimServer(config, speed=speed, ports={a: 0 for a in TABLE3}, q_start=start_q(config))
    await sim.start()
    controllers = {a: ("127.0.0.1", p) for a, p in sim.ports.items()}
    daemon = PlannerDaemon(
        config, host="127.0.0.1", port=0, controllers=controllers, time_scale=speed, cell=cell
    )
    await daemon.start()
    apps = Apps(run)
    try:
        async with asyncio.timeout(TIMEOUT_S):
            while daemon.status.holding:
                await asyncio.sleep(0.01)
        await body(sim, daemon, apps)
    finally:
        await apps.close()
        await daemon.shutdown(drain_timeout=2.0)
        run.collisions = int((await sim.stop())["collisions"])
    return run


async def link_cut_run(config: CellConfig, cell: CellModel, speed: float) -> TcpRun:
    """arm1's controller connection cut mid-motion, restored; both arms keep streaming."""
    run = TcpRun(FAULTS[0])

    async def body(sim: SimServer, d: PlannerDaemon, apps: Apps) -> None:
        releases: list[tuple[str, bool, bool]] = []
        for arm, link in d.links.items():
            original = link.send_command

            def wrapped(cmd: Any, arm: str = arm, original: Any = original) -> None:
                known = all(r.q is not None for r in d.planner.arms)
                releases.append((arm, known, sim.endpoints["arm1"].controller.busy))
                original(cmd)

            link.send_command = wrapped  # type: ignore[method-assign]
        await apps.connect(d.port, config, None, "observer")
        a1 = await apps.connect(d.port, config, "arm1", "application")
        a2 = await apps.connect(d.port, config, "arm2", "application")
        first = (await apps.queue(a1, ["C12"]))[0]
        await apps.queue(a2, ["C22", "C21"])
        await apps.wait_event(_is("started", "arm1", cmd=first), TIMEOUT_S)
        ep = sim.endpoints["arm1"]
        async with asyncio.timeout(TIMEOUT_S):
            while not ep.controller.busy:
                await asyncio.sleep(0.002)
        assert ep.owner is not None
        n_before = len(releases)
        t_cut = time.monotonic()
        ep.owner.writer.close()
        t_hold = await apps.wait_event(
            _is("fault", "arm1", code="controller_failed", active=True), TIMEOUT_S
        )
        run.hold_s = t_hold - t_cut
        await apps.wait_event(_is("fault", "arm1", code="controller_failed", active=False), 30)
        async with asyncio.timeout(TIMEOUT_S):
            while d.planner.arm("arm1").q is None:
                await asyncio.sleep(0.01)
        await apps.queue(a1, ["C11"])  # arm1 works again from where it stands
        await apps.settle()
        for arm, known, arm1_busy in releases[n_before:]:
            if arm == "arm1":
                break  # arm1 released again: its motion from here on is planned and reserved
            if not known or arm1_busy:
                run.problems.append(f"{arm} released while arm1 moved unobserved")

    return await _in_process(config, cell, speed, body, run)


async def app_disconnect_run(config: CellConfig, cell: CellModel, speed: float) -> TcpRun:
    """arm1's application leaves with three commands queued behind one in flight."""
    run = TcpRun(FAULTS[1])

    async def body(sim: SimServer, d: PlannerDaemon, apps: Apps) -> None:
        await apps.connect(d.port, config, None, "observer")
        a1 = await apps.connect(d.port, config, "arm1", "application")
        ids = await apps.queue(a1, ["C12", "C13", "C14", "C11"])
        await apps.wait_event(_is("started", "arm1", cmd=ids[0]), TIMEOUT_S)
        t_close = time.monotonic()
        await a1.close()
        last = 0.0
        for cid in ids[1:]:
            last = max(last, await apps.wait_event(_is("failed", "arm1", cmd=cid), TIMEOUT_S))
        await apps.wait_event(_is("done", "arm1", cmd=ids[0]), TIMEOUT_S)
        run.hold_s = last - t_close
        # the application's own waiters died with it; count what the observer saw
        for t, ev in apps.events:
            if isinstance(ev, m.DoneEvent) and ev.arm == "arm1":
                run.done.add((0, "arm1", ev.cmd))
            elif isinstance(ev, m.FailedEvent) and ev.arm == "arm1":
                run.failed[(0, "arm1", ev.cmd)] = ev.reason
            elif isinstance(ev, m.StartedEvent) and ev.cmd in ids[1:] and t > t_close:
                run.problems.append(f"queued command {ev.cmd} released after the app left")

    return await _in_process(config, cell, speed, body, run)


# ---------------------------------------------------------------- subprocesses: SIGKILL
def free_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Proc:
    """A ``cospace`` subcommand as a child process, its stderr in a file."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.args = args
        self.log = log
        self.proc: asyncio.subprocess.Process | None = None

    async def start(self) -> Proc:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        with self.log.open("ab") as err:
            self.proc = await asyncio.create_subprocess_exec(
                sys.executable,
                "-m",
                "cospace.server.cli",
                *self.args,
                env=env,
                stdout=asyncio.subprocess.PIPE,
                stderr=err,
            )
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    async def wait_log(self, text: str, timeout: float = TIMEOUT_S) -> str:
        """The first line of the log containing ``text`` (waits for it)."""
        async with asyncio.timeout(timeout):
            while True:
                for line in self.log.read_text(errors="replace").splitlines():
                    if text in line:
                        return line
                if self.proc is not None and self.proc.returncode is not None:
                    raise RuntimeError(f"{self.args[0]} exited: {self.log.read_text()[-2000:]}")
                await asyncio.sleep(0.02)

    async def signal(self, sig: int, timeout: float = TIMEOUT_S) -> bytes:
        """Send ``sig``, wait for the exit; what it printed on stdout."""
        assert self.proc is not None
        if self.proc.returncode is None:
            self.proc.send_signal(sig)
        async with asyncio.timeout(timeout):
            out, _ = await self.proc.communicate()
        return out

    async def kill(self) -> None:
        """Make sure it is gone (cleanup)."""
        if self.proc is not None and self.proc.returncode is None:
            self.proc.kill()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.proc.wait(), 5.0)


async def _connect_retry(apps: Apps, port: int, config: CellConfig, arm: str | None,
                         role: m.Role) -> Client:  # fmt: skip
    async with asyncio.timeout(TIMEOUT_S):
        while True:
            try:
                return await apps.connect(port, config, arm, role)
            except (OSError, ConnectionLost):
                await asyncio.sleep(0.02)


def _audit(path: Path) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for line in path.read_text(errors="replace").splitlines():
        with contextlib.suppress(ValueError):
            out.append(json.loads(line))
    return out


async def sigkill_run(
    cell_file: Path, workdir: Path, speed: float = 1.0, *, held: bool = False
) -> TcpRun:
    """``cospace serve`` killed with SIGKILL while arm1 moves, then started again.

    ``held``: under method ``guarded``, killed as soon as the guard holds an arm (its motion
    released and paused at the controller); the restarted daemon must stop that motion before
    it reads the arm back (the sim's log shows the ``stop``), else a later ``resume`` would run
    it unreserved."""
    run = TcpRun(FAULTS[3] if held else FAULTS[2])
    config = load_cell(cell_file)
    workdir.mkdir(parents=True, exist_ok=True)
    journal, audit = workdir / "journal.jsonl", workdir / "audit.jsonl"
    summary = workdir / "sim-summary.json"
    sim = Proc(
        ["sim", "--cell", str(cell_file), "--speed", str(speed), "--start", "table3",
         "--port", "arm1=0", "--port", "arm2=0", "--summary-json", str(summary)],
        workdir / "sim.log",
    )  # fmt: skip
    procs = [sim]
    apps = Apps(run)
    try:
        await sim.start()
        ports: dict[str, int] = {}
        for arm in TABLE3:
            line = await sim.wait_log(f"{arm}: controller endpoint on")
            ports[arm] = int(line.rsplit(":", 1)[1])
        port = free_port()
        serve_args = ["serve", "--cell", str(cell_file), "--port", str(port),
                      "--time-scale", str(speed), "--journal", str(journal),
                      "--audit-log", str(audit)]  # fmt: skip
        if held:
            serve_args += ["--method", "guarded"]
        for arm, arm_port in ports.items():
            serve_args += ["--controller", f"{arm}=127.0.0.1:{arm_port}"]
        first = await Proc(serve_args, workdir / "serve-1.log").start()
        procs.append(first)
        obs = await _connect_retry(apps, port, config, None, "observer")
        async with asyncio.timeout(TIMEOUT_S):
            while (await obs.getStatus()).state != "running":
                await asyncio.sleep(0.02)
        a1 = await apps.connect(port, config, "arm1", "application")
        a2 = await apps.connect(port, config, "arm2", "application")
        ids1 = await apps.queue(a1, ["C12", "C13", "C14", "C11"] * (2 if held else 1))
        await apps.queue(a2, ["C22", "C23", "C24", "C21"] * (2 if held else 1))
        held_arm = ""
        if held:  # the first hold of the guard: killed at once, the motion paused there
            await apps.wait_event(_is("held"), 4 * TIMEOUT_S)
            ev = next(e for _, e in apps.events if _is("held")(e))
            held_arm = str(ev.arm)
            await first.signal(signal.SIGKILL)
            run.notes["held_arm"] = held_arm
            run.notes["held_reason"] = getattr(ev, "reason", "")
        else:
            t_started = await apps.wait_event(_is("started", "arm1", cmd=ids1[0]), TIMEOUT_S)
            # past the controller's overhead: arm1 is moving when the daemon dies
            overhead = config.timing.command_overhead_s / speed
            await asyncio.sleep(max(0.0, t_started + overhead + 0.2 / speed - time.monotonic()))
            await first.signal(signal.SIGKILL)
            run.notes["killed_after_start_s"] = round(time.monotonic() - t_started, 3)
        sim_log_at_kill = len((workdir / "sim.log").read_text(errors="replace"))
        await apps.settle()  # every waiter ends: done before the kill, or outcome unknown
        unknown = run.accepted - run.done - set(run.failed)
        run.notes["outcome_unknown_at_kill"] = len(unknown)
        await apps.close()
        apps = Apps(run, epoch=1)
        t_restart = time.time()
        second = await Proc(serve_args, workdir / "serve-2.log").start()
        procs.append(second)
        obs = await _connect_retry(apps, port, config, "arm1", "observer")
        states: list[str] = []
        async with asyncio.timeout(TIMEOUT_S):
            while True:
                status = await obs.getStatus()
                bits = await obs.getState()
                states.append(status.state + ("+0x10" if bits & STATE_RECOVERING else ""))
                if status.state == "running":
                    break
                await asyncio.sleep(0.01)
        run.notes["states_seen"] = sorted(set(states))
        if "recovering+0x10" not in states:
            run.problems.append(f"no recovering state seen after the restart: {states[:3]}")
        recovered: dict[Key, m.FailedEvent] = {}
        for arm in TABLE3:
            app = await apps.connect(port, config, arm, "application")
            for ev in app.recovered:
                recovered[(0, arm, ev.cmd)] = ev
            apps.track(app, await app.dwell(0.1))  # the arm works again
        for key, ev in recovered.items():
            if key not in unknown:
                run.problems.append(f"{key} reported recovered but its outcome was known")
            if ev.code != "daemon_restarted" or not ev.reason:
                run.problems.append(f"{key}: recovered with {ev.code}: {ev.reason}")
            run.failed[key] = ev.reason
        await apps.settle()
        recs = _audit(audit)
        start = max(i for i, r in enumerate(recs) if r.get("kind") == "recovery_started")
        after = recs[start:]
        kinds = [r.get("kind") for r in after]
        done_at = kinds.index("recovery_complete") if "recovery_complete" in kinds else None
        read = {
            r.get("arm") for r in after[: done_at or 0] if r.get("kind") == "position_read_back"
        }
        first_release = kinds.index("release") if "release" in kinds else None
        if done_at is None or read != set(TABLE3):
            run.problems.append(f"recovery incomplete in the audit log: read back {read}")
        else:
            if first_release is not None and first_release < done_at:
                run.problems.append("a release before every arm was read back")
            run.recovery_s = float(after[done_at]["ts"]) - t_restart
        if not any(
            _is("fault", "arm1", code="recovering", active=False)(e) for _, e in apps.events
        ):
            run.problems.append("the recovering fault was not cleared for the observer")
        run.hold_s = 0.0
        if held:
            after_kill = (workdir / "sim.log").read_text(errors="replace")[sim_log_at_kill:]
            if f"{held_arm} stop" not in after_kill:
                run.problems.append(
                    f"the restarted daemon did not stop {held_arm}'s held motion before reading "
                    "it back"
                )
        await apps.close()
        await second.signal(signal.SIGTERM)
        await sim.signal(signal.SIGTERM)
        run.collisions = int(json.loads(summary.read_text())["collisions"])
        tail = [json.loads(x) for x in journal.read_text().splitlines()][-1]
        if tail.get("k") != "stop":
            run.problems.append("the journal does not end with the clean stop")
    finally:
        await apps.close()
        for proc in procs:
            await proc.kill()
    return run


# ------------------------------------------------------------------------- the matrix
async def tcp_matrix(cell_file: Path, runs: int, workdir: Path, speed: float = 5.0) -> list[TcpRow]:
    """``runs`` runs of each fault; one row per fault."""
    config = load_cell(cell_file)
    cell = CellModel(config)
    rows = [TcpRow(f) for f in FAULTS]
    for i in range(runs):
        rows[0].add(await link_cut_run(config, cell, speed))
        rows[1].add(await app_disconnect_run(config, cell, speed))
        rows[2].add(await sigkill_run(cell_file, workdir / f"run-{i}", speed=min(speed, 1.0)))
        rows[3].add(
            await sigkill_run(cell_file, workdir / f"held-{i}", speed=min(speed, 1.0), held=True)
        )
    return rows


def format_tcp_table(rows: list[TcpRow]) -> str:
    """The TCP matrix as a Markdown table (wall seconds)."""
    lines = [
        "| fault | runs | accepted | done | failed | lost | collisions "
        "| fault→hold worst / median (wall s) | recovery worst (wall s) | failure reasons |",
        "|" + "---|" * 10,
    ]
    for r in rows:
        j = r.as_json()
        hold = "n/a" if j["hold_worst_s"] is None else (
            f"{j['hold_worst_s']:.3f} / {j['hold_median_s']:.3f}"
        )  # fmt: skip
        rec = "n/a" if j["recovery_worst_s"] is None else f"{j['recovery_worst_s']:.2f}"
        lines.append(
            f"| {r.fault} | {r.runs} | {r.accepted} | {r.done} | {r.failed} | {r.lost} "
            f"| {r.collisions} | {hold} | {rec} | {', '.join(sorted(set(r.reasons))) or '-'} |"
        )
    return "\n".join(lines)


def all_kept(rows: list[TcpRow]) -> bool:
    """True when no run lost a command, collided or broke one of its own checks."""
    return all(r.lost == 0 and r.collisions == 0 and not r.problems for r in rows)


__all__ = [
    "FAULTS",
    "TcpRow",
    "TcpRun",
    "all_kept",
    "app_disconnect_run",
    "format_tcp_table",
    "link_cut_run",
    "sigkill_run",
    "tcp_matrix",
]
