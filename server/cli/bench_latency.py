"""``cospace bench latency [--json] [--repeat N] [--moves N]``: planner and relay latencies (µs).

See :mod:`cospace.server.harness.latency`.  The JSON object has ``admission_us`` (cold: sweep and
occupancy caches emptied before each move), ``admission_repeat_us`` (the same moves again,
sweeps cached), ``feedback_us`` and ``deadlock_us`` (method 2), ``guarded_feedback_us`` (a
guarded arm's feedback update, :mod:`cospace.server.harness.guard_latency`; when every arm
declares stop data), ``relay_us`` (8 clients, uvloop:
the daemon's own relay, observers in another process), ``relay_cold_us`` and ``detail`` with
every figure per method, loop and client count, ``relay_in_loop_uvloop_8_clients`` (observers,
application and fake controllers as clients in the daemon's own event loop), and ``conditions``
(:mod:`cospace.server.harness.bench_conditions`: load average, reference kernel µs timed
before and after, the cell's load time apart from every figure).  The text adds each p99 as a
ratio to the reference kernel.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from cospace.robots.cell import load_cell
from cospace.server.cli.args import add_cell_option
from cospace.server.core.cell_model import CellModel
from cospace.server.harness.bench_conditions import Conditions
from cospace.server.harness.guard_latency import guarded_feedback_latencies
from cospace.server.harness.latency import (
    daemon_relay_latency,
    planner_latencies,
    relay_latency,
    run_relay,
)

WORKLOAD_TITLE = {"relay": "the relay", "table3": "Table 3 x2"}
"""``--hold-workload`` choices and how the output names them."""

COLD = (
    "admission_us: sweep and occupancy caches emptied before every submit (stencils and fixed "
    "occupancy kept: cell load); admission_repeat_us: the same moves from the sweep cache"
)


def run_view_cost(args: argparse.Namespace) -> int:
    """``--with-view``: the relay (uvloop, 8 clients) without, then with a live ``cospace
    view`` connected to the daemon, alternating ``--rounds`` times."""
    config = load_cell(args.cell)
    cell = CellModel(config)
    cond = Conditions.start()
    out: dict[str, Any] = {"without_view": [], "with_view": []}
    rates: dict[str, list[float]] = {"without_view": [], "with_view": []}
    for _ in range(args.rounds):
        for key, view in (("without_view", None), ("with_view", args.cell)):

            async def main(view: Any = view, key: str = key) -> dict[str, float]:
                return await daemon_relay_latency(
                    config, cell, clients=8, moves=args.moves, view_cell=view,
                    load_rate=rates[key],
                )  # fmt: skip

            out[key].append(run_relay("uvloop", main))
    cond.finish()
    if args.json:
        print(json.dumps({**out, "observer_queries_per_s": rates, "conditions": cond.as_json()}))
        return 0
    for line in cond.lines():
        print(line)
    print(
        f"{'relay, uvloop, 8 clients (µs)':30}{'p50':>10}{'p99':>10}{'max':>10}{'p99/ref':>10}"
        f"{'observer q/s':>14}"
    )
    for key, rows in out.items():
        for v, rate in zip(rows, rates[key] or [float("nan")] * len(rows), strict=True):
            ratio = cond.ratio(v["p99"])
            print(
                f"{key:30}{v['p50']:>10.1f}{v['p99']:>10.1f}{v['max']:>10.1f}{ratio:>10.3f}"
                f"{rate:>14.0f}"
            )
    print(
        "observer q/s: queries the 7 streaming observers had answered per second meanwhile "
        "(they ask again as soon as answered, so it is the load the daemon carried)"
    )
    return 0


def run_hold_path(args: argparse.Namespace) -> int:
    """``--hold-path``: Table 3 twice under ``guarded`` over loopback TCP (``cospace demo``'s
    processes: simulator, daemon, two applications) at ``--hold-speed``, and the daemon's own
    share of every hold it sent (:class:`~cospace.server.daemon.hold_timing.HoldTiming`)."""
    from pathlib import Path

    from cospace.server.cli.demo_cmd import demo, hold_path_lines
    from cospace.server.cli.serve_cmd import run_loop

    config = load_cell(args.cell)
    cond = Conditions.start()
    result: dict[str, Any] = {}

    async def main() -> None:
        result.update(
            await demo(
                config,
                Path(args.cell).resolve(),
                "guarded",
                args.hold_speed,
                True,
                args.hold_workload,
                args.hold_turns,
            )
        )

    run_loop(main())
    cond.finish()
    out = {
        "hold_path": result["daemon_hold_path"],
        "completion_s": result["completion_s"],
        "collisions": result["collisions"],
        "speed": args.hold_speed,
        "workload": args.hold_workload,
        "turns": args.hold_turns,
        "conditions": cond.as_json(),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    for line in cond.lines():
        print(line)
    print(
        f"{WORKLOAD_TITLE[args.hold_workload]}"
        f"{f' ({args.hold_turns} turns per arm)' if args.hold_workload == 'relay' else ''}"
        " under guarded over loopback TCP at "
        f"{args.hold_speed:g}x real time: "
        f"{result['completion_s']:.2f} s, {result['collisions']} collisions"
    )
    lines = hold_path_lines(result["daemon_hold_path"])
    print("\n".join(lines) if lines else "no pause sent")
    return 0


def run(args: argparse.Namespace) -> int:
    """Measure and print."""
    if args.with_view:
        return run_view_cost(args)
    if args.hold_path:
        return run_hold_path(args)
    config = load_cell(args.cell)
    t0 = time.perf_counter()
    cell = CellModel(config)
    load_s = time.perf_counter() - t0
    cond = Conditions.start()
    cond.notes["cell_load_s"] = round(load_s, 3)
    cond.notes["cold"] = COLD
    detail: dict[str, Any] = {}
    for method in ("interlock", "allocation"):
        detail[method] = planner_latencies(cell, method, repeat=args.repeat)
    warm = planner_latencies(cell, "allocation", repeat=args.repeat, cold=False)
    detail["allocation"]["admission_repeat_us"] = warm["admission_us"]
    if all(a.stop is not None for a in config.arms):  # the guarded method needs stop data
        guarded_feedback_latencies(config, cell)  # a first run: its sweeps, first calls
        guard = guarded_feedback_latencies(config, cell)
        detail["guarded"] = {
            "feedback_us": guard["guarded_feedback_us"],
            "other_feedback_us": guard["other_feedback_us"],
        }
        cond.notes["guarded"] = (
            "feedback_us: reports of an arm under a partial movement authority, Table 3 x2 in "
            f"lockstep ({guard['guarded_reports']} reports), the second of two runs; "
            "other_feedback_us: the run's other reports"
        )
    for loop_kind in ("asyncio", "uvloop"):
        for n in (2, 8):

            async def main(n: int = n) -> dict[str, float]:
                return await daemon_relay_latency(config, cell, clients=n, moves=args.moves)

            detail[f"relay_{loop_kind}_{n}_clients"] = run_relay(loop_kind, main)

    async def in_loop_main() -> dict[str, float]:
        return await relay_latency(config, cell, clients=8, moves=args.moves)

    detail["relay_in_loop_uvloop_8_clients"] = run_relay("uvloop", in_loop_main)

    async def cold_main() -> dict[str, float]:
        return await daemon_relay_latency(config, cell, clients=8, moves=args.moves, cold=True)

    detail["relay_cold_uvloop_8_clients"] = run_relay("uvloop", cold_main)
    cond.finish()
    out = {
        **detail["allocation"],
        **(
            {"guarded_feedback_us": detail["guarded"]["feedback_us"]} if "guarded" in detail else {}
        ),
        "conditions": cond.as_json(),
        "relay_us": detail["relay_uvloop_8_clients"],
        "relay_cold_us": detail["relay_cold_uvloop_8_clients"],
        "detail": detail,
    }
    if args.json:
        print(json.dumps(out))
        return 0
    for line in cond.lines():
        print(line)
    print(f"{'figure (µs)':40}{'p50':>10}{'p99':>10}{'max':>10}{'p99/ref':>10}")

    def row(name: str, v: dict[str, float]) -> None:
        ratio = cond.ratio(v["p99"])
        print(f"{name:40}{v['p50']:>10.1f}{v['p99']:>10.1f}{v['max']:>10.1f}{ratio:>10.3f}")

    for method in ("interlock", "allocation", "guarded"):
        for k, v in detail.get(method, {}).items():
            row(method + " " + k, v)
    for k, v in detail.items():
        if k.startswith("relay"):
            row(k, v)
    return 0


def register_bench(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``latency`` to the ``bench`` subcommands."""
    p = sub.add_parser(
        "latency",
        help="planner admission/feedback/deadlock and relay latency, µs",
        description="Time, in µs (p50/p99), the planner's admission of a 300 mm move, a "
        "feedback update and a deadlock check, and the relay of an application's move to its "
        "controller over loopback sockets (asyncio and uvloop, 2 and 8 clients; the observers "
        "streaming queries from another process, and once from the daemon's own loop).",
    )
    add_cell_option(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--repeat", type=int, default=200, help="planner samples per figure")
    p.add_argument("--moves", type=int, default=200, help="relayed moves per configuration")
    p.add_argument(
        "--with-view",
        action="store_true",
        help="only the relay (uvloop, 8 clients) without and with a live `cospace view` "
        "connected (the view's cost to the daemon)",
    )
    p.add_argument("--rounds", type=int, default=2, help="--with-view: alternations of the two (2)")
    p.add_argument(
        "--hold-path",
        action="store_true",
        help="only the daemon's share of the guarded method's holds: a workload under guarded "
        "over loopback TCP (the demo's processes), input handled -> pause written, and the "
        "planner ticks' intervals",
    )
    p.add_argument(
        "--hold-workload",
        choices=sorted(WORKLOAD_TITLE),
        default="relay",
        help="--hold-path: relay (default: each arm enters right behind the other leaving, so "
        "the guard holds moving arms) or table3 (Table 3 x2: its pauses go with their release)",
    )
    p.add_argument(
        "--hold-turns",
        type=int,
        default=20,
        help="--hold-path: turns at the spot per arm in the relay (default 20: about 200 s)",
    )
    p.add_argument(
        "--hold-speed",
        type=float,
        default=1.0,
        help="--hold-path: simulator speed, x real time (default 1: planner time is wall time)",
    )
    p.set_defaults(func=run)
