"""``cospace sim --cell FILE [--speed K] [--protocol mli|hses|ur]``: the emulated controllers of a
cell as MLI endpoints, or as Yaskawa HSES endpoints.

``--protocol hses`` serves each arm's controller over the High Speed Ethernet Server (UDP) at
the ``hses`` address of its ``[arms.yaskawa]`` table instead
(:class:`cospace.sim_backend.hses.server.HsesSimServer`), for ``cospace adapter yaskawa``;
``--udp-loss``, ``--udp-duplicate``, ``--udp-delay-ms``, ``--udp-jitter-ms`` inject network
faults into both directions and ``--alarm ARM=T:CODE`` raises a controller alarm at sim time T.

``--protocol ur`` serves each arm's controller as a Universal Robots controller at the ``host``
of its ``[arms.ur]`` table (RTDE on 30004, URScript on its ``script_port``, the dashboard on
29999: :class:`cospace.sim_backend.ur.server.UrSimServer`), for ``cospace adapter ur``;
``--protective-stop ARM=T`` puts an arm in a protective stop at sim time T;
``--protective-stop-on-signal ARM`` does it when the process gets SIGUSR1 (fault drills that
need it at a moment they choose, ``cospace verify tcp --controllers ur``).

One TCP listener per arm at the arm's ``controller`` address (docs/protocol.md §7), served by
:class:`cospace.sim_backend.mli_server.SimServer`; sim time runs ``--speed`` times faster than the
wall clock (match the planner's ``cospace serve --time-scale``).  Human-readable log lines go to
stderr.  On SIGINT / SIGTERM (or after ``--duration`` s of sim time) it stops and prints the
run's summary as one JSON object on stdout: ``collisions``, ``min_clearance_mm``,
``sim_time_s``, ``wall_time_s``, ``commands_done``, ``arms`` (and a few more); with
``--summary-json FILE`` it also writes it to FILE.

``--start table3`` puts arm1 and arm2 at their first Table 3 pose (C11, C21) by the
simulator's IK; the default start is each arm's ``home_q_deg`` from the cell file (zeros if
none).  This is the thin command-line wrapper: everything else lives in ``sim_backend``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import signal
import sys
from collections.abc import Coroutine
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cospace.clients.scenarios.table3 import TABLE3
from cospace.robots.cell import CellConfig, CellFileError, load_cell
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.cli.args import add_cell_option
from cospace.server.cli.cell_cmd import EXIT_BAD_CELL, EXIT_OK
from cospace.sim_backend.controller import PathDeviation
from cospace.sim_backend.hses.server import HsesSimServer, UdpFaults
from cospace.sim_backend.mli_server import SimServer, solve_start_q
from cospace.sim_backend.ur.server import UrSimServer

FloatArray = npt.NDArray[np.float64]

EXIT_SIM_FAILED = 1
"""Exit status when the simulation loop failed or a listener could not be bound."""
START_CHOICES = ("home", "table3", "relay")


def start_configurations(cell: CellConfig, start: str) -> dict[str, FloatArray]:
    """Per-arm start q (rad) for ``--start``: {} for ``home``; for ``table3`` the IK of the
    first Table 3 pose of each cell arm Table 3 names; for ``relay`` the IK of each paper-cell
    arm's waiting pose of :mod:`~cospace.server.harness.relay_workload` (ValueError if
    unreachable)."""
    if start == "home":
        return {}
    names = {a.name for a in cell.arms}
    out: dict[str, FloatArray] = {}
    if start == "relay":
        from cospace.server.harness.relay_workload import side

        for arm in ("arm1", "arm2"):
            if arm in names:
                out[arm] = solve_start_q(cell, arm, tool_pose_mm_deg(*side(arm)))
        return out
    for arm, program in TABLE3.items():
        if arm in names:
            out[arm] = solve_start_q(cell, arm, tool_pose_mm_deg(*program[0][1]))
    return out


def _parse_ports(items: list[str]) -> dict[str, int]:
    ports: dict[str, int] = {}
    for item in items:
        arm, sep, port = item.partition("=")
        if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"--port takes ARM=PORT (0-65535), got {item!r}")
        ports[arm] = int(port)
    return ports


def parse_off_path(items: list[str]) -> dict[str, PathDeviation]:
    """``--off-path ARM=joint`` (joint interpolation of tool-pose moves) or
    ``ARM=offset:DX,DY,DZ`` (every tool-pose target missed by that vector, mm in W) ->
    per-arm :class:`PathDeviation` (ValueError if malformed)."""
    out: dict[str, PathDeviation] = {}
    for item in items:
        arm, sep, kind = item.partition("=")
        if not sep or not arm:
            raise ValueError(f"--off-path takes ARM=joint or ARM=offset:DX,DY,DZ, got {item!r}")
        if kind == "joint":
            out[arm] = PathDeviation(joint_interpolation=True)
            continue
        name, _, values = kind.partition(":")
        parts = values.split(",")
        if name != "offset" or len(parts) != 3:
            raise ValueError(f"--off-path takes ARM=joint or ARM=offset:DX,DY,DZ, got {item!r}")
        dx, dy, dz = (float(v) / 1000.0 for v in parts)
        out[arm] = PathDeviation(tool_offset_m=(dx, dy, dz))
    return out


def _run_loop(main: Coroutine[Any, Any, int], loop_name: str) -> int:
    """Run ``main`` on uvloop (``auto``: if installed) or plain asyncio."""
    if loop_name != "asyncio":
        try:
            import uvloop
        except ImportError:
            if loop_name == "uvloop":
                raise
        else:
            result: int = uvloop.run(main)
            return result
    return asyncio.run(main)


def parse_alarms(items: list[str]) -> list[tuple[str, float, int]]:
    """``--alarm ARM=T:CODE`` -> (arm, sim time s, alarm code) (ValueError if malformed)."""
    out = []
    for item in items:
        arm, sep, rest = item.partition("=")
        t_text, sep2, code = rest.partition(":")
        if not (sep and sep2 and arm and code.isdigit()):
            raise ValueError(f"--alarm takes ARM=T:CODE (T in s of sim time), got {item!r}")
        out.append((arm, float(t_text), int(code)))
    return out


async def _alarm_later(server: HsesSimServer, arm: str, t: float, code: int) -> None:
    while server.sim_time < t:
        await asyncio.sleep(0.005)
    server.raise_alarm(arm, code, f"ALARM {code} (injected)")


Server = SimServer | HsesSimServer | UrSimServer


def parse_protective_stops(items: list[str]) -> list[tuple[str, float]]:
    """``--protective-stop ARM=T`` -> (arm, sim time s) (ValueError if malformed)."""
    out = []
    for item in items:
        arm, sep, t_text = item.partition("=")
        try:
            t = float(t_text)
        except ValueError:
            t = math.nan
        if not (sep and arm and math.isfinite(t)):
            raise ValueError(f"--protective-stop takes ARM=T (T in s of sim time), got {item!r}")
        out.append((arm, t))
    return out


async def _protective_stop_later(server: UrSimServer, arm: str, t: float) -> None:
    while server.sim_time < t:
        await asyncio.sleep(0.005)
    server.protective_stop(arm, "injected (--protective-stop)")


async def run_sim(server: Server, duration_s: float | None) -> dict[str, Any]:
    """Start ``server``, run until SIGINT / SIGTERM, ``duration_s`` of sim time or a failure
    of its loop; stop it and return its summary."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    await server.start()
    waiters: list[asyncio.Task[Any]] = [
        asyncio.create_task(stop.wait()),
        asyncio.create_task(server.done.wait()),
    ]
    if duration_s is not None:
        waiters.append(asyncio.create_task(asyncio.sleep(duration_s / server.speed)))
    try:
        await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in waiters:
            task.cancel()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError):
                loop.remove_signal_handler(sig)
    return await server.stop()


def run(args: argparse.Namespace) -> int:
    """Entry of ``cospace sim``."""
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        cell = load_cell(args.cell)
    except CellFileError as err:
        print(f"cospace sim: {err}", file=sys.stderr)
        return EXIT_BAD_CELL
    server: Server
    try:
        q_start = start_configurations(cell, args.start)
        alarms = parse_alarms(args.alarm)
        pstops = parse_protective_stops(args.protective_stop)
        if (pstops or args.protective_stop_on_signal) and args.protocol != "ur":
            raise ValueError("--protective-stop is for --protocol ur")
        names = [x.name for x in cell.arms]
        unknown = [a for a in args.protective_stop_on_signal if a not in names]
        if unknown:
            raise ValueError(f"--protective-stop-on-signal: no arm named {unknown[0]!r}")
        if args.protocol == "ur":
            if args.off_path or alarms or args.udp_loss or args.udp_duplicate or args.port:
                raise ValueError(
                    "--off-path, --alarm, --udp-* and --port are not for --protocol ur"
                )
            hosts = {a.name: args.host for a in cell.arms} if args.host else None
            yaws = {}
            for item in args.ur_base_yaw_deg:
                arm, sep, text = item.partition("=")
                if not sep or arm not in names:
                    raise ValueError(f"--ur-base-yaw-deg takes ARM=DEG for an arm, got {item!r}")
                yaws[arm] = float(text)
            server = UrSimServer(
                cell,
                speed=args.speed,
                q_start=q_start,
                hosts=hosts,
                reaction_s=args.ur_reaction_s,
                base_yaw_deg=yaws,
            )
        elif args.protocol == "hses":
            if args.off_path:
                raise ValueError("--off-path is for --protocol mli")
            server = HsesSimServer(
                cell,
                speed=args.speed,
                ports=_parse_ports(args.port),
                q_start=q_start,
                host=args.host,
                faults=UdpFaults(
                    loss=args.udp_loss,
                    duplicate=args.udp_duplicate,
                    delay_s=args.udp_delay_ms / 1000.0,
                    jitter_s=args.udp_jitter_ms / 1000.0,
                    seed=args.udp_seed,
                ),
            )
        else:
            if alarms or args.udp_loss or args.udp_duplicate or args.udp_delay_ms:
                raise ValueError("--alarm and --udp-* are for --protocol hses")
            server = SimServer(
                cell,
                speed=args.speed,
                ports=_parse_ports(args.port),
                q_start=q_start,
                host=args.host,
                deviations=parse_off_path(args.off_path),
            )
    except ValueError as err:
        print(f"cospace sim: {err}", file=sys.stderr)
        return EXIT_BAD_CELL

    async def main() -> int:
        injected = []
        if isinstance(server, HsesSimServer):
            injected = [
                asyncio.ensure_future(_alarm_later(server, arm, t, code)) for arm, t, code in alarms
            ]
        if isinstance(server, UrSimServer):
            injected = [
                asyncio.ensure_future(_protective_stop_later(server, arm, t)) for arm, t in pstops
            ]
            ur_server = server

            def on_signal() -> None:
                for arm in args.protective_stop_on_signal:
                    ur_server.protective_stop(arm, "injected (SIGUSR1)")

            if args.protective_stop_on_signal:
                asyncio.get_running_loop().add_signal_handler(signal.SIGUSR1, on_signal)
        try:
            summary = await run_sim(server, args.duration)
        except OSError as err:
            print(f"cospace sim: cannot listen: {err}", file=sys.stderr)
            return EXIT_SIM_FAILED
        finally:
            for task in injected:
                task.cancel()
        text = json.dumps(summary, sort_keys=True)
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
        if args.summary_json is not None:
            Path(args.summary_json).write_text(text + "\n", encoding="utf-8")
        return EXIT_SIM_FAILED if server.error is not None else EXIT_OK

    return _run_loop(main(), args.loop)


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0.0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``sim`` subcommand to the ``cospace`` parser."""
    p = subparsers.add_parser(
        "sim",
        help="run the emulated controllers of a cell as MLI endpoints",
        description=(
            "Serve each arm's emulated controller (PTP trajectories, IK, MuJoCo ground truth) "
            "as an MLI controller endpoint at the arm's `controller` address. Prints a JSON "
            "summary on stdout at exit (SIGINT/SIGTERM or --duration)."
        ),
    )
    add_cell_option(p)
    p.add_argument(
        "--speed",
        type=_positive,
        default=1.0,
        metavar="K",
        help="sim seconds per wall second (default 1); match `cospace serve --time-scale`",
    )
    p.add_argument(
        "--start",
        choices=START_CHOICES,
        default="home",
        help="start configuration: the cell's home_q (default) or Table 3's first poses",
    )
    p.add_argument(
        "--summary-json",
        type=Path,
        default=None,
        metavar="FILE",
        help="also write the exit summary (JSON) to FILE",
    )
    p.add_argument(
        "--duration",
        type=_positive,
        default=None,
        metavar="S",
        help="stop after S seconds of sim time (default: run until SIGINT/SIGTERM)",
    )
    p.add_argument(
        "--host", default=None, help="listen address for every arm (default: the cell's)"
    )
    p.add_argument(
        "--port",
        action="append",
        default=[],
        metavar="ARM=PORT",
        help="listen port of one arm (repeatable; 0 = any free port; default: the cell's)",
    )
    p.add_argument(
        "--off-path",
        action="append",
        default=[],
        metavar="ARM=joint|ARM=offset:DX,DY,DZ",
        help="fault injection: ARM's controller leaves the modelled path (joint interpolation "
        "of tool-pose moves, or a constant tool-pose error in mm); repeatable",
    )
    p.add_argument(
        "--protocol",
        choices=("mli", "hses", "ur"),
        default="mli",
        help="mli: MLI endpoints at each arm's controller address (default); hses: Yaskawa "
        "HSES (UDP) endpoints at each arm's [arms.yaskawa] hses address; ur: Universal Robots "
        "controllers (RTDE 30004, URScript, dashboard 29999) at each arm's [arms.ur] host",
    )
    p.add_argument(
        "--protective-stop",
        action="append",
        default=[],
        metavar="ARM=T",
        help="ur: put ARM's controller in a protective stop at T s of sim time (repeatable)",
    )
    p.add_argument(
        "--ur-base-yaw-deg",
        action="append",
        default=[],
        metavar="ARM=DEG",
        help="ur: ARM's controller reports and reads poses in a base frame turned DEG about z "
        "from the model's (default the cell's ur.base_yaw_deg; a wrong cell for --check)",
    )
    p.add_argument(
        "--protective-stop-on-signal",
        action="append",
        default=[],
        metavar="ARM",
        help="ur: put ARM's controller in a protective stop when the process gets SIGUSR1 "
        "(repeatable)",
    )
    p.add_argument(
        "--ur-reaction-s",
        type=float,
        default=0.0,
        metavar="S",
        help="ur: the emulated controllers' delay before a stopj / stopl brakes (s, sim time)",
    )
    p.add_argument(
        "--udp-loss", type=float, default=0.0, metavar="P", help="hses: datagram loss (0..1)"
    )
    p.add_argument(
        "--udp-duplicate",
        type=float,
        default=0.0,
        metavar="P",
        help="hses: probability a datagram is delivered twice (0..1)",
    )
    p.add_argument(
        "--udp-delay-ms", type=float, default=0.0, metavar="MS", help="hses: datagram delay"
    )
    p.add_argument(
        "--udp-jitter-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="hses: uniform extra delay 0..MS",
    )
    p.add_argument("--udp-seed", type=int, default=0, help="hses: seed of the fault injection")
    p.add_argument(
        "--alarm",
        action="append",
        default=[],
        metavar="ARM=T:CODE",
        help="hses: raise controller alarm CODE on ARM at T s of sim time (repeatable)",
    )
    p.add_argument(
        "--loop",
        choices=("auto", "asyncio", "uvloop"),
        default="auto",
        help="event loop (default auto: uvloop when installed)",
    )
    p.add_argument("--log-level", default="info", help="debug, info, warning (default info)")
    p.set_defaults(func=run)
