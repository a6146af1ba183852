"""``cospace verify random``: randomised ground-truth verification of a cell (see
:mod:`cospace.server.harness.verify`); ``cospace verify faults``: the same under feedback-link and
controller faults (:mod:`cospace.server.harness.faults`); ``cospace verify tcp``: socket and process
faults over loopback TCP, the daemon and simulator as real processes for SIGKILL
(:mod:`cospace.server.harness.tcp_faults`); ``cospace verify hostile``: classes of attack by local
processes on a live simulator + daemon while an application moves its arm
(:mod:`cospace.server.harness.hostile`); ``cospace verify soak``: all of it together for M
minutes (:mod:`cospace.server.harness.soak`).  Exit code 0 when no scenario failed (with
``--no-avoidance``: when collisions were seen, i.e. the check itself can fail), 1 otherwise."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

from cospace.robots.cell import CellConfig, CellFileError, load_cell
from cospace.server.cli.args import PAPER_CELL, cell_argument
from cospace.server.cli.cell_cmd import EXIT_BAD_CELL
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import METHOD_NAMES
from cospace.server.harness import hostile, soak, tcp_faults, tcp_faults_ur
from cospace.server.harness.deadlock_explain import Explanation, explain_seed
from cospace.server.harness.faults import all_kept, fault_matrix, format_table
from cospace.server.harness.progress import Progress, ProgressCallback
from cospace.server.harness.verify import VerifyReport, trace_scenario, verify_random


def run(args: argparse.Namespace) -> int:
    """Entry of ``cospace verify random``."""
    try:
        config = load_cell(args.cell)
    except CellFileError as err:
        print(f"cospace verify: {err}", file=sys.stderr)
        return EXIT_BAD_CELL
    method = "none" if args.no_avoidance else args.method

    # on stderr in both modes (a bar on a terminal, a line every 5 % otherwise): a long run
    # shows how far it got even if it is stopped
    bar = Progress(args.scenarios, "verify random", line_step=0.05, unit="scenarios")

    def progress(i: int, rep: VerifyReport) -> None:
        bar.advance(
            i - bar.done,
            f"{rep.collisions} collisions, {rep.invariant_violations} invariant violations, "
            f"{rep.stalls} stalls",
        )

    if args.jobs < 1:
        print("cospace verify: --jobs must be at least 1", file=sys.stderr)
        return 2
    rep = verify_random(
        config, args.scenarios, args.seed, method=method, progress=progress, jobs=args.jobs
    )
    bar.close()
    if args.trace is not None:
        trace_scenario(config, args.cell, args.seed, args.trace, method=method)
        print(f"trace of seed {args.seed} written to {args.trace}", file=sys.stderr)
    out = rep.as_json()
    explained = _explain(args, config, method, rep) if args.explain else []
    if explained:
        out["explain"] = [e.as_json() for e in explained]
    if args.json:
        print(json.dumps(out))
    else:
        print(f"cell {out['cell']}, method {out['method']}, seeds {args.seed}..")
        for k in (
            "scenarios",
            "commands",
            "collisions",
            "collision_scenarios",
            "invariant_violations",
            "stalls",
            "failed_commands",
            "failed_by_code",
            "deadlock_failures",
            "deadlock_scenarios",
            "strays",
            "returns",
            "displaced_scenarios",
            "displaced_taken",
            "displaced_closed",
            "min_clearance_mm",
            "first_failure_seed",
            "wall_s",
            "sim_s",
        ):
            print(f"  {k:22} {out[k]}")
        if rep.displaced_seeds:
            print(f"  seeds ending displaced: {out['displaced_seeds']}")
        if rep.displaced_other_seeds:
            print(f"  of those, neither taken nor closed: {out['displaced_other_seeds']}")
        if rep.first_failure:
            print(f"  first failure: {rep.first_failure}")
            print(f"  failing seeds: {out['failure_seeds']}")
            print(
                f"  replay: cospace verify random --cell {args.cell} --scenarios 1 "
                f"--seed {rep.first_failure_seed} --method {method}"
            )
        if rep.deadlock_seeds:
            print(f"  seeds with a deadlock failure: {out['deadlock_seeds']}")
        if rep.failed_seeds:
            print(f"  seeds with a failed command: {out['failed_seeds']}")
        for e in explained:
            for line in e.lines():
                print(f"  {line}")
    if args.no_avoidance:
        return 0 if rep.collisions > 0 else 1
    return 0 if rep.first_failure_seed is None else 1


MAX_EXPLAINED = 5
"""Seeds with a deadlock failure that ``--explain`` explains (the first ones)."""


def _explain(
    args: argparse.Namespace, config: CellConfig, method: str, rep: VerifyReport
) -> list[Explanation]:
    """``--explain``: replay the first MAX_EXPLAINED seeds with a deadlock failure and explain
    each failure (:mod:`cospace.server.harness.deadlock_explain`)."""
    cell = CellModel(config)
    out: list[Explanation] = []
    for seed in rep.deadlock_seeds[:MAX_EXPLAINED]:
        out.extend(explain_seed(config, cell, seed, method))
    return out


def run_faults(args: argparse.Namespace) -> int:
    """Entry of ``cospace verify faults``: the feedback fault matrix; exit 0 when every row kept
    the promises (no collision, invariant violation or lost command; every freeze held)."""
    try:
        config = load_cell(args.cell)
    except CellFileError as err:
        print(f"cospace verify: {err}", file=sys.stderr)
        return EXIT_BAD_CELL
    bar = ProgressCallback("verify faults", unit="faults")
    rows = fault_matrix(config, args.runs, args.seed, method=args.method, progress=bar)
    bar.close()
    if args.json:
        print(json.dumps([r.as_json() for r in rows]))
    else:
        print(
            f"cell {config.name}, method {args.method}, {args.runs} runs per fault, "
            f"seeds {args.seed}.."
        )
        print(format_table(rows))
        for r in rows:
            if r.first_problem:
                print(f"  {r.fault}: {r.first_problem}")
    return 0 if all_kept(rows) else 1


def run_tcp(args: argparse.Namespace) -> int:
    """Entry of ``cospace verify tcp``: the TCP fault matrix; exit 0 when every run kept its
    promises (no collision, no lost command, its own checks passed)."""
    try:
        load_cell(args.cell)
    except CellFileError as err:
        print(f"cospace verify: {err}", file=sys.stderr)
        return EXIT_BAD_CELL
    if args.controllers == "ur":
        return _run_tcp_ur(args)
    with tempfile.TemporaryDirectory(prefix="cospace-verify-tcp-") as tmp:
        work = Path(args.workdir) if args.workdir is not None else Path(tmp)
        speed = 5.0 if args.speed is None else args.speed
        rows = asyncio.run(tcp_faults.tcp_matrix(args.cell, args.runs, work, speed=speed))
    if args.json:
        print(json.dumps([r.as_json() for r in rows]))
    else:
        print(f"cell {args.cell}, {args.runs} runs per fault, speed {speed:g}")
        print(tcp_faults.format_tcp_table(rows))
        for r in rows:
            for p in r.problems:
                print(f"  {r.fault}: {p}")
    return 0 if tcp_faults.all_kept(rows) else 1


def _run_tcp_ur(args: argparse.Namespace) -> int:
    """``cospace verify tcp --controllers ur``: the UR path's rows
    (:mod:`cospace.server.harness.tcp_faults_ur`); the cell defaults to ur_pair."""
    cell = cell_argument("ur_pair") if args.cell == PAPER_CELL else args.cell
    speed = 2.0 if args.speed is None else args.speed
    try:
        import rtde_receive  # noqa: F401
    except ImportError:
        print("cospace verify: --controllers ur needs ur-rtde (cospace[ur])", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="cospace-verify-tcp-ur-") as tmp:
        work = Path(args.workdir) if args.workdir is not None else Path(tmp)
        try:
            runs: list[tcp_faults.TcpRun] = []
            matrix = tcp_faults_ur.ur_matrix(cell, args.runs, work, speed=speed, done=runs)
            rows = asyncio.run(matrix)
        except ValueError as err:
            print(f"cospace verify: {err}", file=sys.stderr)
            return EXIT_BAD_CELL
    if args.json:
        print(json.dumps([r.as_json() for r in rows]))
    else:
        print(f"cell {cell}, controllers ur, {args.runs} runs per fault, speed {speed:g}")
        print(tcp_faults.format_tcp_table(rows))
        print("emulated controllers, per run:")
        for run in runs:
            print("  " + tcp_faults_ur.controller_line(run))
        for r in rows:
            for p in r.problems:
                print(f"  {r.fault}: {p}")
    return 0 if tcp_faults.all_kept(rows) else 1


def run_hostile(args: argparse.Namespace) -> int:
    """Entry of ``cospace verify hostile``: exit 0 when every attack kept every criterion (the
    application's moves all done, the controller links never lost, RSS growth < 10 MiB, the
    daemon's fds back to their baseline)."""
    try:
        load_cell(args.cell)
    except CellFileError as err:
        print(f"cospace verify: {err}", file=sys.stderr)
        return EXIT_BAD_CELL
    plan = hostile.QUICK if args.quick else hostile.FULL
    if args.speed is not None:
        plan = dataclasses.replace(plan, speed=args.speed)
    attacks = tuple(args.attack) if args.attack else hostile.ATTACKS
    with tempfile.TemporaryDirectory(prefix="cospace-verify-hostile-") as tmp:
        work = Path(args.workdir) if args.workdir is not None else Path(tmp)
        bar = ProgressCallback("verify hostile", unit="attacks")
        report = asyncio.run(hostile.hostile_run(str(args.cell), work, plan, attacks, bar))
        bar.close()
    if args.json:
        print(json.dumps(report))
    else:
        print(hostile.format_report(report))
    return 0 if report["ok"] else 1


def run_soak(args: argparse.Namespace) -> int:
    """Entry of ``cospace verify soak``: exit 0 when every criterion held (RSS growth < 10 MiB,
    fds, tasks and sessions back to their baseline, every accepted command ended, 0 collisions,
    no traceback in the daemon's log, every cut link reconnected)."""
    try:
        load_cell(args.cell)
    except CellFileError as err:
        print(f"cospace verify: {err}", file=sys.stderr)
        return EXIT_BAD_CELL
    if args.minutes <= 0:
        print("cospace verify: --minutes must be positive", file=sys.stderr)
        return 2
    plan = soak.soak_plan(args.minutes, args.speed)
    with tempfile.TemporaryDirectory(prefix="cospace-verify-soak-") as tmp:
        work = Path(args.workdir) if args.workdir is not None else Path(tmp)
        report = asyncio.run(soak.soak_run(str(args.cell), work, plan))
    if args.json:
        print(json.dumps(report))
    else:
        print(soak.format_report(report))
    return 0 if report["ok"] else 1


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``verify random``."""
    p = subparsers.add_parser(
        "verify",
        help="randomised ground-truth verification",
        description="Check the planner against ground truth: random command streams (random), "
        "feedback-link faults in the lockstep simulator (faults), faults over loopback TCP "
        "with real processes (tcp), attacks by local processes (hostile), and all of it "
        "together for minutes (soak).",
    )
    sub = p.add_subparsers(dest="verify_command", required=True, metavar="KIND")
    r = sub.add_parser(
        "random",
        help="random command streams in the lockstep simulator",
        description="Random reachable command streams per scenario seed in the lockstep "
        "simulator with MuJoCo ground truth, the planner's invariants checked after every "
        "sampling step: collisions, invariant violations, stalls, failed commands.",
    )
    r.add_argument(
        "--cell",
        type=cell_argument,
        default=PAPER_CELL,
        metavar="FILE",
        help="cell file or shipped cell name (default: paper)",
    )
    r.add_argument(
        "--scenarios", type=int, default=100, metavar="N", help="scenarios to run (default 100)"
    )
    r.add_argument(
        "--seed", type=int, default=1, metavar="S", help="seed of the first scenario (default 1)"
    )
    r.add_argument(
        "--method",
        choices=METHOD_NAMES,
        default="allocation",
        help="release method (default allocation)",
    )
    r.add_argument("--no-avoidance", action="store_true", help="run without the planner")
    r.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="worker processes (scenarios are independent; totals are the same)",
    )
    r.add_argument(
        "--trace",
        type=Path,
        default=None,
        metavar="OUT",
        help="also write the trace of seed S (JSON lines) for `cospace view --replay OUT`",
    )
    r.add_argument("--json", action="store_true", help="print one JSON object")
    r.add_argument(
        "--explain",
        action="store_true",
        help=f"for the first {MAX_EXPLAINED} seeds with a deadlock failure: how many sampled "
        "poses of the blocking arm would free the waiter's path, and why none was reachable",
    )
    r.set_defaults(func=run)
    f = sub.add_parser(
        "faults",
        help="random scenarios under feedback-link faults (the matrix)",
        description="The fault matrix in the lockstep simulator: feedback delay, drop, freeze, "
        "reorder, duplicate, and controllers off the modelled path (docs/faults.md).",
    )
    f.add_argument(
        "--cell",
        type=cell_argument,
        default=PAPER_CELL,
        metavar="FILE",
        help="cell file or shipped cell name (default: paper)",
    )
    f.add_argument("--runs", type=int, default=5, metavar="N", help="runs per fault")
    f.add_argument(
        "--seed", type=int, default=1, metavar="S", help="seed of the first run (default 1)"
    )
    f.add_argument(
        "--method",
        choices=METHOD_NAMES,
        default="allocation",
        help="release method (default allocation)",
    )
    f.add_argument("--json", action="store_true", help="print a JSON list of rows")
    f.set_defaults(func=run_faults)
    t = sub.add_parser(
        "tcp",
        help="link cut, app disconnect and daemon SIGKILL over loopback TCP (the matrix)",
        description="The fault matrix over loopback TCP with `cospace sim` and `cospace serve` "
        "as processes: controller link cut, application disconnect, daemon SIGKILL and restart "
        "(docs/faults.md).",
    )
    t.add_argument(
        "--cell",
        type=cell_argument,
        default=PAPER_CELL,
        metavar="FILE",
        help="cell file or shipped cell name (default: paper)",
    )
    t.add_argument("--runs", type=int, default=3, metavar="N", help="runs per fault")
    t.add_argument(
        "--speed",
        type=float,
        default=None,
        help="sim (and planner) seconds per wall second (default 5; the SIGKILL runs use at "
        "most 1; --controllers ur: default 2)",
    )
    t.add_argument(
        "--controllers",
        choices=("mli", "ur"),
        default="mli",
        help="mli: the matrix against `cospace sim` (default); ur: the UR path's rows (UR "
        "adapter SIGKILL, RTDE link cut, protective stop) through `cospace adapter ur` and "
        "`cospace sim --protocol ur` (cell default ur_pair; needs cospace[ur])",
    )
    t.add_argument("--workdir", default=None, help="keep logs, journal and audit log here")
    t.add_argument("--json", action="store_true", help="print a JSON list of rows")
    t.set_defaults(func=run_tcp)
    h = sub.add_parser(
        "hostile",
        help="floods, idle and storming connections, non-readers and bad input against a live "
        "simulator + daemon while an application moves",
        description="Start `cospace sim` and `cospace serve` on loopback, keep an application "
        "moving arm1 through Table 3, and run each attack from a child process: per attack its "
        "size and duration, the application's moves done/failed and latency, whether both "
        "controller links stayed up, the daemon's RSS and open fds. Exit 1 if any criterion "
        "failed.",
    )
    h.add_argument(
        "--cell",
        type=cell_argument,
        default=PAPER_CELL,
        metavar="FILE",
        help="cell file or shipped cell name (default: paper)",
    )
    h.add_argument(
        "--quick", action="store_true", help="a few seconds per attack, fewer sockets (tests)"
    )
    h.add_argument(
        "--attack",
        action="append",
        choices=hostile.ATTACKS,
        default=None,
        help="run only this attack (repeatable; default: all)",
    )
    h.add_argument(
        "--speed",
        type=float,
        default=None,
        help="sim (and planner) seconds per wall second (default: 1, with --quick 4)",
    )
    h.add_argument("--workdir", default=None, help="keep the daemon's and simulator's logs here")
    h.add_argument("--json", action="store_true", help="print one JSON object")
    h.set_defaults(func=run_hostile)
    s = sub.add_parser(
        "soak",
        help="applications, observers, hostile clients and controller faults together for M "
        "minutes",
        description="Start `cospace sim` and `cospace serve` on loopback (the daemon dials the "
        "controllers through relays that can cut them) and run for M minutes: both arms' "
        "applications moving through Table 3 (arm2's leaving with commands queued now and "
        "then), watching and querying observers, the hostile attacks in turn at a lower "
        "intensity, a controller link cut and restored periodically. Samples the daemon's RSS, "
        "open fds and asyncio tasks; exit 1 if any criterion failed (docs/faults.md).",
    )
    s.add_argument(
        "--cell",
        type=cell_argument,
        default=PAPER_CELL,
        metavar="FILE",
        help="cell file or shipped cell name (default: paper)",
    )
    s.add_argument(
        "--minutes",
        type=float,
        default=10.0,
        metavar="M",
        help="minutes of load (default 10; under 2 every period shrinks)",
    )
    s.add_argument(
        "--speed",
        type=float,
        default=None,
        help="sim (and planner) seconds per wall second (default 1, under 2 min 6)",
    )
    s.add_argument("--workdir", default=None, help="keep the daemon's and simulator's logs here")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=run_soak)
