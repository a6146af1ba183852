"""``cospace demo``: the whole product on loopback, with the paper's Table 3 run twice.

Starts the emulated controllers (``cospace sim`` in a child process, so MuJoCo has its own core),
the planner daemon, and two application clients that connect over TCP with their credentials and
send their arm's Table 3 commands; waits for every command to be done; prints the completion time
(s of simulated time), the method and the ground-truth collision count, and compares with the
lockstep run of the same workload (``bench table4``).

``--controllers hses`` puts a real controller adapter in the path instead: the HSES emulator
(:class:`~cospace.sim_backend.hses.server.HsesSimServer`, in this process) stands for the arms'
MOTOMAN controllers, and one Yaskawa adapter per arm
(:class:`~cospace.adapters.yaskawa.endpoint.YaskawaEndpoint`) serves its controller endpoint:
daemon -> adapter -> yrcom -> UDP -> emulator -> simulated arms.  The cell's arms need
``[arms.yaskawa]`` tables (``--cell paper_hses``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from cospace.clients.client import Client, connect
from cospace.clients.scenarios.table3 import table3_program
from cospace.robots.cell import CellConfig, CellFileError, load_cell
from cospace.server.cli.args import add_cell_option
from cospace.server.cli.cell_cmd import EXIT_BAD_CELL, EXIT_OK
from cospace.server.cli.serve_cmd import run_loop
from cospace.server.core.methods import METHOD_NAMES
from cospace.server.daemon.logs import setup_logging
from cospace.server.daemon.service import PlannerDaemon

START_TIMEOUT_S = 30.0
"""Wall seconds allowed for the simulator to listen and every arm's position to be known."""


def free_ports(n: int) -> list[int]:
    """``n`` currently free TCP ports on 127.0.0.1."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


async def _wait_listening(port: int, deadline: float) -> None:
    while True:
        try:
            _r, w = await asyncio.open_connection("127.0.0.1", port)
            w.close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"simulator did not listen on port {port}") from None
            await asyncio.sleep(0.05)


async def _run_arm(client: Client, arm: str) -> float:
    """Send ``arm``'s Table 3 program; return the planner time (s) of its last ``done``."""
    ids = []
    for _label, pose in table3_program(arm):
        ids.append(await client.move_to_pose_mm_deg(*pose))
    last = 0.0
    for cid in ids:
        ev = await client.wait_done(cid, timeout=600.0)
        last = max(last, ev.t)
    return last


WORKLOADS = ("table3", "relay")
"""What the two applications run: the paper's Table 3 twice, or the relay
(:mod:`cospace.server.harness.relay_workload`: each arm enters right behind the other leaving)."""
WORKLOAD_START = {"table3": "table3", "relay": "relay"}
"""The simulator's ``--start`` for each workload."""


async def _run_relay(client: Client, arm: str, observer: Client, turns: int) -> float:
    """Run ``arm``'s relay program of ``turns`` turns; return the planner time (s) of its last
    ``taskDone``."""
    from cospace.clients.apps.common import run_plan
    from cospace.server.harness.relay_workload import relay_plans

    plans = relay_plans(arm, turns)
    await run_plan(client, plans, app="relay", observer=observer, task_timeout=600.0)
    return float((await client.wait_task(plans[-1].name, timeout=600.0)).t)


async def _run_programs(
    config: CellConfig,
    method: str,
    speed: float,
    controllers: dict[str, tuple[str, int]],
    deadline: float | None = None,
    workload: str = "table3",
    turns: int = 6,
) -> tuple[float, Any, dict[str, Any]]:
    """The daemon on ``controllers``, two clients running ``workload`` (:data:`WORKLOADS`):
    (completion s, the planner's stats, the daemon's hold path); ``deadline``
    (``time.monotonic``) for the arms' positions to be known, else :data:`START_TIMEOUT_S` from
    now."""
    arms = list(controllers)
    daemon: PlannerDaemon | None = PlannerDaemon(
        config,
        method=method,
        host="127.0.0.1",
        port=0,
        controllers=controllers,
        time_scale=speed,
    )
    assert daemon is not None
    try:
        await daemon.start()
        if deadline is None:
            deadline = time.monotonic() + START_TIMEOUT_S
        while daemon.planner.holding_all() is not None or any(
            r.q is None for r in daemon.planner.arms
        ):
            if time.monotonic() > deadline:
                raise TimeoutError(f"positions not known: {daemon.planner.holding_all()}")
            await asyncio.sleep(0.02)
        creds = config.network.credentials
        clients = [
            await connect(
                "127.0.0.1",
                daemon.port,
                role="application",
                arm=a,
                credential=creds.get(a),
                client="cospace-demo",
            )
            for a in arms
        ]
        observer = await connect(
            "127.0.0.1",
            daemon.port,
            role="observer",
            credential=config.network.observer_credential,
            client="cospace-demo",
        )
        t_start = daemon.now()
        try:
            if workload == "relay":
                runs = [
                    _run_relay(c, a, observer, turns) for c, a in zip(clients, arms, strict=True)
                ]
            else:
                runs = [_run_arm(c, a) for c, a in zip(clients, arms, strict=True)]
            ends = await asyncio.gather(*runs)
        finally:
            for c in [*clients, observer]:
                await c.close()
        stats = daemon.planner.stats
        hold_path = daemon.hold_timing.summary()
        await daemon.shutdown(drain_timeout=5.0)
        daemon = None
        return max(ends) - t_start, stats, hold_path
    finally:
        if daemon is not None:
            with contextlib.suppress(Exception):
                await daemon.shutdown(drain_timeout=1.0)


async def demo_hses(config: CellConfig, method: str, speed: float) -> dict[str, Any]:
    """The demo through the Yaskawa adapters and the HSES emulator (all in this process, on
    ephemeral loopback ports); returns the result object."""
    from cospace.adapters.yaskawa.endpoint import YaskawaEndpoint
    from cospace.server.cli.sim_cmd import start_configurations
    from cospace.sim_backend.hses.server import HsesSimServer

    arms = [a.name for a in config.arms[:2]]
    missing = [a for a in arms if config.arm(a).yaskawa is None]
    if missing:
        raise ValueError(
            f"--controllers hses needs [arms.yaskawa] tables ({', '.join(missing)} has none); "
            "try --cell paper_hses"
        )
    wall0 = time.monotonic()
    emulator = HsesSimServer(
        config,
        speed=speed,
        ports=dict.fromkeys(arms, 0),
        q_start=start_configurations(config, "table3"),
    )
    await emulator.start()
    adapters: list[YaskawaEndpoint] = []
    try:
        arms_cfg = []
        for arm_cfg in config.arms:
            y = arm_cfg.yaskawa
            if arm_cfg.name in arms and y is not None:
                y = y.model_copy(update={"hses": f"127.0.0.1:{emulator.ports[arm_cfg.name]}"})
            arms_cfg.append(arm_cfg.model_copy(update={"yaskawa": y}))
        cell = config.model_copy(update={"arms": arms_cfg})
        for name in arms:
            ep = YaskawaEndpoint(cell, name, speed=speed, port=0)
            await ep.start()
            adapters.append(ep)
        completion, stats, hold_path = await _run_programs(
            config, method, speed, {ep.arm.name: ("127.0.0.1", ep.port) for ep in adapters}
        )
    finally:
        summaries = [await ep.stop() for ep in adapters]
        summary = await emulator.stop()
    return {
        "completion_s": round(completion, 3),
        "method": method,
        "collisions": summary.get("collisions"),
        "min_clearance_mm": summary.get("min_clearance_mm"),
        "waiting_positions": stats.waiting_positions,
        "step_asides": stats.step_asides,
        "speed": speed,
        "wall_s": round(time.monotonic() - wall0, 2),
        "daemon_hold_path": hold_path,
        "adapters": summaries,
        "transport": "TCP loopback: 2 applications -> planner daemon -> 2 Yaskawa adapters "
        "-> yrcom -> UDP -> HSES emulator",
    }


async def demo(
    config: CellConfig,
    cell_path: Path,
    method: str,
    speed: float,
    quiet: bool,
    workload: str = "table3",
    turns: int = 6,
) -> dict[str, Any]:
    """Run the demo's ``workload`` (:data:`WORKLOADS`) on ``config`` (loaded from
    ``cell_path``, which the simulator process reads too); returns the result object."""
    if workload not in WORKLOADS:
        raise ValueError(f"workload: one of {', '.join(WORKLOADS)} (got {workload!r})")
    arms = [a.name for a in config.arms[:2]]
    ports = free_ports(len(arms))
    tmp = tempfile.mkdtemp(prefix="cospace-demo-")
    summary_path = Path(tmp) / "sim-summary.json"
    cmd = [
        sys.executable,
        "-m",
        "cospace.server.cli",
        "sim",
        "--cell",
        str(cell_path),
        "--speed",
        str(speed),
        "--start",
        WORKLOAD_START[workload],
        "--summary-json",
        str(summary_path),
        "--log-level",
        "warning",
    ]
    for arm, port in zip(arms, ports, strict=True):
        cmd += ["--port", f"{arm}={port}"]
    sim = await asyncio.create_subprocess_exec(
        *cmd,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=None if not quiet else asyncio.subprocess.DEVNULL,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    wall0 = time.monotonic()
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        for port in ports:
            await _wait_listening(port, deadline)
        completion, stats, hold_path = await _run_programs(
            config,
            method,
            speed,
            {a: ("127.0.0.1", p) for a, p in zip(arms, ports, strict=True)},
            deadline,
            workload,
            turns,
        )
    finally:
        if sim.returncode is None:
            sim.send_signal(signal.SIGTERM)
            try:
                await asyncio.wait_for(sim.wait(), 20.0)
            except TimeoutError:
                sim.kill()
    summary: dict[str, Any] = {}
    if summary_path.exists():
        summary = json.loads(summary_path.read_text())
    return {
        "completion_s": round(completion, 3),
        "method": method,
        "collisions": summary.get("collisions"),
        "min_clearance_mm": summary.get("min_clearance_mm"),
        "waiting_positions": stats.waiting_positions,
        "step_asides": stats.step_asides,
        "speed": speed,
        "wall_s": round(time.monotonic() - wall0, 2),
        "daemon_hold_path": hold_path,
        "workload": workload,
        "transport": "TCP loopback: 2 applications -> planner daemon -> 2 controller endpoints",
    }


def hold_path_lines(h: dict[str, Any] | None) -> list[str]:
    """The daemon's hold path (:class:`~cospace.server.daemon.hold_timing.HoldTiming`) as text:
    nothing when no ``pause`` was sent."""
    if not h or not sum(h["pauses"].values()):
        return []
    lines = []
    for kind, v in h["input_to_pause_us"].items():
        n = h["pauses"][kind]
        lines.append(
            f"daemon hold path: {n} pause(s) of a moving arm after a {kind}, input handled -> "
            "pause written "
            f"p50 {v['p50']:.0f} / p99 {v['p99']:.0f} / max {v['max']:.0f} µs"
        )
    r = h.get("at_release_us")
    if r:
        lines.append(
            f"daemon hold path: {h['pauses']['at_release']} pause(s) written with their motion's"
            f" release (not yet moving), input handled -> pause written p50 {r['p50']:.0f} / "
            f"max {r['max']:.0f} µs"
        )
    t = h["tick_interval_ms"]
    if t:
        lines.append(
            f"planner tick interval p50 {t['p50']:.1f} / p99 {t['p99']:.1f} / max {t['max']:.1f}"
            " ms (wall)"
        )
    return lines


def run(args: argparse.Namespace) -> int:
    """Entry of ``cospace demo``."""
    setup_logging("text", "warning" if not args.verbose else "info")
    try:
        config = load_cell(args.cell)
    except CellFileError as err:
        print(f"cospace demo: {err}", file=sys.stderr)
        return EXIT_BAD_CELL
    if not args.json:
        print(
            f"cospace demo: cell {config.name!r}, method {args.method}, simulator at "
            f"{args.speed:g}x real time; Table 3 run twice by two application clients over TCP"
        )
    result: dict[str, Any] = {}

    async def main() -> None:
        if args.controllers == "hses":
            result.update(await demo_hses(config, args.method, args.speed))
            return
        result.update(
            await demo(config, Path(args.cell).resolve(), args.method, args.speed, quiet=args.json)
        )

    try:
        run_loop(main())
    except ValueError as err:
        print(f"cospace demo: {err}", file=sys.stderr)
        return EXIT_BAD_CELL
    if args.lockstep:
        from cospace.server.harness.table4 import run_table4

        _report, res = run_table4(config, methods=(args.method,))
        t_lock = res[args.method].makespan
        result["lockstep_s"] = round(t_lock, 3)
        result["vs_lockstep"] = round(result["completion_s"] / t_lock - 1.0, 4)
    if args.json:
        print(json.dumps(result))
    else:
        r = result
        print(f"completion time: {r['completion_s']:.2f} s (simulated), method {r['method']}")
        print(
            f"ground-truth collisions: {r['collisions']}, min clearance {r['min_clearance_mm']} mm"
        )
        print(f"waiting positions: {r['waiting_positions']}, step-asides: {r['step_asides']}")
        for line in hold_path_lines(r.get("daemon_hold_path")):
            print(line)
        if "lockstep_s" in result:
            print(
                f"lockstep run of the same workload: {result['lockstep_s']:.2f} s "
                f"({100 * result['vs_lockstep']:+.1f} %)"
            )
        print(f"wall time {result['wall_s']:.1f} s")
    return EXIT_OK if result.get("collisions") == 0 else 1


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``demo``."""
    p = subparsers.add_parser(
        "demo",
        help="simulator + daemon + two clients on loopback, Table 3 x2",
        description="Run the emulated controllers (a child process), the planner daemon and "
        "two application clients over loopback TCP, the paper's Table 3 commands twice; print "
        "the completion time, ground-truth collisions and clearance, waiting positions and "
        "step-asides, and the lockstep run of the same workload.",
    )
    add_cell_option(p)
    p.add_argument(
        "--method",
        choices=METHOD_NAMES,
        default="allocation",
        help="release method (default allocation)",
    )
    p.add_argument(
        "--speed", type=float, default=5.0, help="simulator speed, x real time (default 5)"
    )
    p.add_argument(
        "--controllers",
        choices=("sim", "hses"),
        default="sim",
        help="sim: the MLI simulator (default); hses: Yaskawa adapters over the HSES emulator "
        "(the cell needs [arms.yaskawa] tables: --cell paper_hses)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--no-lockstep",
        dest="lockstep",
        action="store_false",
        help="skip the lockstep comparison run",
    )
    p.add_argument(
        "--verbose", action="store_true", help="log at info level (default: warnings only)"
    )
    p.set_defaults(func=run)
