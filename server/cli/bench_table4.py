"""``cospace bench table4 [--cell FILE] [--json] [--charts DIR]``: the paper's Table 3/4 experiment.

Runs the Table 3 commands twice on the cell (default: the paper's) in the lockstep simulator
with MuJoCo ground truth, without avoidance (T1), with method 1 (T2), with method 2 (T3) and
with every improved method, and prints the completion times, Q by the paper's formula (1),
ground-truth collisions, minimum clearance, waiting-position and step-aside counts.  ``--charts``
writes one SVG command chart per method in the style of the paper's Fig. 15.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from cospace.robots.cell import CellFileError, load_cell
from cospace.server.cli.args import add_cell_option
from cospace.server.cli.cell_cmd import EXIT_BAD_CELL, EXIT_OK
from cospace.server.core.methods import METHOD_NAMES
from cospace.server.harness.table4 import format_report, q_value, run_table4


def run(args: argparse.Namespace) -> int:
    """Run the experiment and print the report; exit code."""
    try:
        config = load_cell(args.cell)
    except CellFileError as err:
        print(f"cospace: {err}", file=sys.stderr)
        return EXIT_BAD_CELL
    report, results = run_table4(config, methods=METHOD_NAMES, charts=args.charts, oracle=True)
    improved: dict[str, Any] = {}
    for m, r in results.items():
        if m in ("none", "interlock", "allocation"):
            continue
        improved[m] = {
            "T": round(r.makespan, 3),
            "Q": round(q_value(report["T1"], report["T2"], r.makespan), 4),
            "collisions": r.collisions,
        }
    report["improved"] = improved
    if args.json:
        print(json.dumps(report, allow_nan=False, default=_no_nan))
    else:
        print(format_report(report))
        for m, v in improved.items():
            print(f"improved method {m!r}: T = {v['T']:.2f} s, Q = {v['Q']:.3f}")
        if args.charts is not None:
            print(f"charts written to {args.charts}/")
    bad = sum(r.collisions for m, r in results.items() if m != "none")
    return EXIT_OK if bad == 0 else 1


def _no_nan(v: object) -> object:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return str(v)


def register_bench(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``table4`` to the ``bench`` subcommands."""
    p = sub.add_parser(
        "table4",
        help="the paper's Table 3/4 experiment: T1, T2, T3, Q, collisions",
        description="Table 3 run twice with no avoidance, method 1, method 2 and improved methods.",
    )
    add_cell_option(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--charts", type=Path, default=None, metavar="DIR", help="write SVG charts")
    p.set_defaults(func=run)
