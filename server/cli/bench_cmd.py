"""``cospace bench kinematics [--cell FILE] [--json] [--repeat N]``: timing of hot planner calls.

A benchmark, not a test: it measures, on one cell (default ``deploy/cells/paper.toml`` of this
checkout), the wall time per call of

- ``fk_us``: forward kinematics (tool pose) of one configuration;
- ``ik_us``: IK of a pose from a neighbouring seed (the configuration a few degrees per joint,
  about one 25 mm path sample, away), as the path sampler calls it;
- ``occupancy_us``: the common elements occupied by one configuration (link spheres + stencil),
  computed each time (the cell's occupancy cache emptied first);
- ``path_occupancy_300mm_us``: the sweep of a 300 mm straight tool move (IK every 25 mm,
  refinement, per-segment occupancy and the EWS check: :meth:`CellModel.sweep`), computed
  each time (the cell's sweep cache emptied first);

each reported as ``{"p50": ..., "p99": ...}`` in microseconds.  Configurations and moves come
from a fixed random seed over every arm of the cell, so runs are comparable.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
import numpy.typing as npt

from cospace.robots.cell import CellFileError
from cospace.robots.frames import MM
from cospace.server.cli import (
    bench_apps,
    bench_latency,
    bench_scale,
    bench_scenarios,
    bench_table4,
)
from cospace.server.cli.args import add_cell_option
from cospace.server.cli.cell_cmd import EXIT_BAD_CELL, EXIT_OK, build_cell
from cospace.server.core.cell_model import CellModel
from cospace.server.core.paths import PathError

FloatArray = npt.NDArray[np.float64]

DEFAULT_REPEAT = 1000
"""Timed calls per metric (the sweep metric uses a tenth of it, at least 5): a few seconds."""
MOVE_LENGTH = 0.300
"""Length (m) of the benchmarked straight tool move."""
NEIGHBOUR_STEP = 0.03
"""Joint offset (rad, per joint, random sign) between an IK seed and its target's configuration."""
RNG_SEED = 20130705
MOVE_CANDIDATES = 400
"""Random (start, direction) pairs tried to find accepted 300 mm moves."""
MOVES = 8
"""Distinct accepted 300 mm moves the sweep metric cycles through."""

Stats = dict[str, float]


def _time_calls(calls: list[Callable[[], object]], repeat: int) -> Stats:
    """p50 / p99 (µs) of ``repeat`` timed calls cycling through ``calls`` (one warm-up each)."""
    for c in calls:
        c()
    samples = np.empty(repeat)
    for i in range(repeat):
        c = calls[i % len(calls)]
        t0 = time.perf_counter_ns()
        c()
        samples[i] = (time.perf_counter_ns() - t0) / 1e3
    return {
        "p50": round(float(np.percentile(samples, 50)), 2),
        "p99": round(float(np.percentile(samples, 99)), 2),
    }


def _random_configs(
    cell: CellModel, rng: np.random.Generator, per_arm: int
) -> list[tuple[int, FloatArray]]:
    out: list[tuple[int, FloatArray]] = []
    for a in cell.arms:
        qs = rng.uniform(a.kin.q_lower, a.kin.q_upper, size=(per_arm, a.kin.nq))
        out.extend((a.index, q) for q in qs)
    return out


def _moves(cell: CellModel, rng: np.random.Generator) -> list[tuple[int, FloatArray, FloatArray]]:
    """Up to :data:`MOVES` accepted 300 mm straight moves ``(arm, q_start, X_target)``."""
    found: list[tuple[int, FloatArray, FloatArray]] = []
    for i in range(MOVE_CANDIDATES):
        a = cell.arms[i % len(cell.arms)]
        q0 = rng.uniform(a.kin.q_lower, a.kin.q_upper)
        d = rng.normal(size=3)
        X1 = a.kin.fk(q0)
        X1[:3, 3] += MOVE_LENGTH * d / np.linalg.norm(d)
        try:
            cell.sweep(a.index, q0, X_target=X1)
        except PathError:
            continue
        found.append((a.index, q0, X1))
        if len(found) == MOVES:
            break
    return found


def _cold_occupancy(cell: CellModel, arm: int, q: FloatArray) -> object:
    """An occupancy computed, not taken from the cell's occupancy cache."""
    cell.clear_occupancy_cache()
    return cell.occupancy(arm, q)


def _cold_sweep(cell: CellModel, arm: int, q0: FloatArray, X1: FloatArray) -> object:
    """A sweep computed, not taken from the cell's sweep cache."""
    cell.clear_sweep_cache()
    return cell.sweep(arm, q0, X_target=X1)


def bench_kinematics(cell: CellModel, repeat: int) -> dict[str, Any]:
    """Run the kinematics benchmark on ``cell``; ``repeat`` timed calls per metric."""
    rng = np.random.default_rng(RNG_SEED)
    configs = _random_configs(cell, rng, 32)
    fk_calls: list[Callable[[], object]] = []
    ik_calls: list[Callable[[], object]] = []
    occ_calls: list[Callable[[], object]] = []
    for arm, q in configs:
        kin = cell.arms[arm].kin
        X = kin.fk(q)
        offset = NEIGHBOUR_STEP * rng.choice([-1.0, 1.0], size=kin.nq)
        seed = np.clip(q + offset, kin.q_lower, kin.q_upper)
        fk_calls.append(partial(kin.fk, q))
        ik_calls.append(partial(kin.ik, X, seed))
        occ_calls.append(partial(_cold_occupancy, cell, arm, q))
    moves = _moves(cell, rng)
    sweep_calls: list[Callable[[], object]] = [
        partial(_cold_sweep, cell, arm, q0, X1) for arm, q0, X1 in moves
    ]
    result: dict[str, Any] = {
        "cell": cell.config.name,
        "repeat": repeat,
        "fk_us": _time_calls(fk_calls, repeat),
        "ik_us": _time_calls(ik_calls, repeat),
        "occupancy_us": _time_calls(occ_calls, repeat),
        "path_occupancy_300mm_us": (
            _time_calls(sweep_calls, max(5, repeat // 10)) if sweep_calls else None
        ),
        "moves": len(moves),
        "move_length_mm": MOVE_LENGTH / MM,
    }
    return result


METRICS = (
    ("fk_us", "FK (tool pose)"),
    ("ik_us", "IK from a neighbouring seed"),
    ("occupancy_us", "occupancy of one configuration"),
    ("path_occupancy_300mm_us", "sweep of a 300 mm straight move"),
)


def format_table(result: dict[str, Any], source: str) -> str:
    """Human-readable table of :func:`bench_kinematics`'s result."""
    lines = [
        f"cospace bench kinematics: cell {result['cell']!r} ({source}), "
        f"{result['repeat']} calls per metric",
        f"{'metric':<36} {'p50 µs':>10} {'p99 µs':>10}",
    ]
    for key, label in METRICS:
        st = result[key]
        if st is None:
            lines.append(f"{label:<36} {'n/a':>10} {'n/a':>10}  (no accepted move found)")
        else:
            lines.append(f"{label:<36} {st['p50']:>10.1f} {st['p99']:>10.1f}")
    return "\n".join(lines)


def run_kinematics(args: argparse.Namespace) -> int:
    """``cospace bench kinematics``: returns the exit code (0, or 2 for an unusable cell file)."""
    if args.repeat < 1:
        print("cospace bench kinematics: --repeat must be at least 1", file=sys.stderr)
        return EXIT_BAD_CELL
    try:
        cell = build_cell(args.cell)
    except CellFileError as err:
        print(f"cospace bench kinematics: {err}", file=sys.stderr)
        return EXIT_BAD_CELL
    result = bench_kinematics(cell, args.repeat)
    if args.json:
        print(json.dumps(result))
    else:
        print(format_table(result, str(args.cell)))
    return EXIT_OK


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``bench`` subcommand (with ``kinematics``) to the ``cospace`` parser."""
    bench = subparsers.add_parser(
        "bench",
        help="benchmarks (timings, not tests)",
        description="Benchmarks: the paper's experiments (table4, apps, oracle, run) and "
        "timings of the planner, kinematics and relay (kinematics, latency, scale).",
    )
    sub = bench.add_subparsers(dest="bench_command", required=True, metavar="BENCHMARK")
    kin = sub.add_parser(
        "kinematics",
        help="p50/p99 of FK, IK, occupancy and a 300 mm path sweep, in µs",
        description="Time FK, IK, occupancy of a configuration and a 300 mm move's sweep (µs).",
    )
    add_cell_option(kin)
    kin.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    kin.add_argument(
        "--repeat",
        type=int,
        default=DEFAULT_REPEAT,
        metavar="N",
        help=f"timed calls per metric (default {DEFAULT_REPEAT}; the sweep uses N/10, at least 5)",
    )
    kin.set_defaults(func=run_kinematics)
    bench_table4.register_bench(sub)
    bench_scenarios.register_bench(sub)
    bench_apps.register_bench(sub)
    bench_latency.register_bench(sub)
    bench_scale.register_bench(sub)
