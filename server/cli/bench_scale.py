"""``cospace bench scale [--json] [--repeat N] [--sim-seconds S]``: growth of the planner's
latencies with arms, voxel size, workspace size and move length, and the lockstep simulator's
speed (see :mod:`cospace.server.harness.scale`).  A benchmark: it measures and prints, asserts
nothing.

The JSON object has ``baseline``, ``planner`` (per axis a list of cases, each with
``admission_us``, ``feedback_us``, ``deadlock_us`` as ``{p50, p99, max}`` and ``ratio`` to the
axis's first case), ``sim`` (per arm count ``realtime_x`` wall and ``cpu_realtime_x``) and
``lockstep_run`` (planner + simulator on the paper cell's Table 3).
"""

from __future__ import annotations

import argparse
import json
import sys

from cospace.server.harness.scale import bench_scale, format_scale


def run(args: argparse.Namespace) -> int:
    """Measure and print; exit code 0 (2 for bad arguments)."""
    if args.repeat < 2 or args.sim_seconds <= 0:
        print("cospace bench scale: --repeat must be >= 2, --sim-seconds > 0", file=sys.stderr)
        return 2
    result = bench_scale(repeat=args.repeat, sim_seconds=args.sim_seconds)
    print(json.dumps(result) if args.json else format_scale(result))
    return 0


def register_bench(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``scale`` to the ``bench`` subcommands."""
    p = sub.add_parser(
        "scale",
        help="planner latency growth (arms, voxel, workspace, move) and simulator speed",
        description="How the planner's admission and feedback latency grow with 2, 4 and 8 "
        "arms, the voxel size, the workspace volume and the move length, and the lockstep "
        "simulator's speed (x real time).",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--repeat", type=int, default=60, help="moves timed per case (default 60)")
    p.add_argument("--sim-seconds", type=float, default=20.0, help="simulated seconds per sim case")
    p.set_defaults(func=run)
