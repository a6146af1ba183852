"""Randomised ground-truth verification (``cospace verify random``).

Each scenario draws, from its own seed, a start configuration and a short random program per
arm: PTP targets biased into the common workspace, gripper and dwell commands, and a random start
time per arm; then runs it in the lockstep simulator with MuJoCo ground truth and the planner's
invariants checked after every step.  A scenario fails on a ground-truth collision, an invariant
violation (an arm's true occupancy outside its reservation; reservations of different arms are
disjoint by construction) or a stall (queued commands not finished within a generous bound).
Scenario ``i`` of a run with seed ``S`` has seed ``S + i``, so ``--seed S+i --scenarios 1``
replays it.
"""

from __future__ import annotations

import math
import multiprocessing
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cospace.protocol.commands import Command, Dwell, Gripper, PtpMove
from cospace.robots.cell import CellConfig
from cospace.robots.frames import DEG, tool_pose
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import make_method
from cospace.server.core.paths import PathError
from cospace.server.core.trapezoid import move_duration
from cospace.server.harness.lockstep_run import (
    CLOSED,
    TAKEN,
    ProgramStep,
    RunResult,
    run_programs,
)
from cospace.server.harness.scenario_setup import SEED_Q
from cospace.server.harness.trace import TraceWriter

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

COMMON_BIAS = 0.6
"""Share of PTP targets drawn inside the common workspace."""
MAX_LISTED = 100
"""Failing scenario seeds listed in the report (the count is always complete)."""
MAX_TRIES = 400
"""Random draws allowed to find one valid target."""


@dataclass
class VerifyReport:
    """Totals of a verification run (see :func:`verify_random`)."""

    cell: str
    method: str
    scenarios: int = 0
    commands: int = 0
    collisions: int = 0
    collision_scenarios: int = 0
    invariant_violations: int = 0
    stalls: int = 0
    failed_commands: int = 0
    deadlock_failures: int = 0
    """Of ``failed_commands``: failed after waiting ``deadlock_fail_s`` in a deadlock no
    step-aside resolved (the other arm keeps the space in every pose tried)."""
    deadlock_scenarios: int = 0
    """Scenarios with at least one deadlock failure."""
    deadlock_seeds: list[int] = field(default_factory=list)
    failed_seeds: list[int] = field(default_factory=list)
    failed_by_code: dict[str, int] = field(default_factory=dict)
    """``failed_commands`` by the failure's code: ``unreachable`` / ``out_of_workspace`` are
    the target validation rule refusing a path (no joint solution along the modelled line),
    ``deadlock`` a deadlock no step-aside resolved, ``failed`` a controller's (a guard stop
    among them)."""
    """Scenarios with at least one failed command (any reason)."""
    strays: int = 0
    """Held arms the guard stopped for straying from their declared stop profile (``guarded``;
    with honest controllers every one is a false alarm)."""
    returns: int = 0
    """Displaced arms the planner sent back to their last commanded pose."""
    displaced_scenarios: int = 0
    """Scenarios in which some arm did not end at its last commanded pose (ground truth)."""
    displaced_seeds: list[int] = field(default_factory=list)
    displaced_taken: int = 0
    """Of ``displaced_scenarios``: those where every arm off its pose had it taken by another
    arm standing at its own last commanded pose (no way back exists)."""
    displaced_closed: int = 0
    """Of ``displaced_scenarios``, not counted in ``displaced_taken``: those where every arm off
    its pose had it taken or had no free way back that the planner's own search of the final
    cell finds, every way held by arms standing at their own last commanded poses (its pose is
    free but hemmed in; the search is not complete, so this is its limit, not a proof)."""
    displaced_other_seeds: list[int] = field(default_factory=list)
    """Displaced scenarios neither taken nor closed: arms the planner did not put back."""
    min_clearance_m: float = math.inf
    first_failure_seed: int | None = None
    first_failure: str = ""
    wall_s: float = 0.0
    sim_s: float = 0.0
    failures: list[dict[str, Any]] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        """The documented JSON object."""
        return {
            "cell": self.cell,
            "method": self.method,
            "scenarios": self.scenarios,
            "commands": self.commands,
            "collisions": self.collisions,
            "collision_scenarios": self.collision_scenarios,
            "invariant_violations": self.invariant_violations,
            "stalls": self.stalls,
            "failed_commands": self.failed_commands,
            "deadlock_failures": self.deadlock_failures,
            "deadlock_scenarios": self.deadlock_scenarios,
            "deadlock_seeds": self.deadlock_seeds[:MAX_LISTED],
            "failed_seeds": self.failed_seeds[:MAX_LISTED],
            "failed_by_code": dict(sorted(self.failed_by_code.items())),
            "strays": self.strays,
            "returns": self.returns,
            "displaced_scenarios": self.displaced_scenarios,
            "displaced_seeds": self.displaced_seeds[:MAX_LISTED],
            "displaced_taken": self.displaced_taken,
            "displaced_closed": self.displaced_closed,
            "displaced_other_seeds": self.displaced_other_seeds[:MAX_LISTED],
            "min_clearance_mm": _mm(self.min_clearance_m),
            "first_failure_seed": self.first_failure_seed,
            "first_failure": self.first_failure,
            "failure_seeds": [f["seed"] for f in self.failures[:MAX_LISTED]],
            "wall_s": round(self.wall_s, 2),
            "sim_s": round(self.sim_s, 1),
        }


def _mm(v: float) -> float | None:
    return round(v * 1000, 1) if math.isfinite(v) else None


class ScenarioGenerator:
    """Draws random valid programs on one cell."""

    def __init__(self, cell: CellModel) -> None:
        self.cell = cell
        self.centre = np.mean([a.kin.X_WB[:3, 3] for a in cell.arms], axis=0)
        if not cell.derived:
            self.common_lo = cell.cws_lo
            self.common_hi = cell.cws_hi
        else:
            self.common_lo = self.centre + np.array([-0.25, -0.25, 0.1])
            self.common_hi = self.centre + np.array([0.25, 0.25, 0.45])

    def start_occupancy(self, arm: int, q: FloatArray) -> IntArray:
        """Elements arm ``arm`` standing at ``q`` occupies with its tracking margin: start poses
        must be apart by that much, or the first motion of either would already reserve
        elements the other stands in (the cell's own model calls such arms touching)."""
        kin = self.cell.arms[arm].kin
        grown = kin.radius_arg + kin.tracking_margin
        return self.cell.common_only(self.cell.grid.occupied(kin.sphere_centres(q), grown))

    def _seeds(self, arm: int) -> list[FloatArray]:
        a = self.cell.arms[arm]
        seeds = [a.home_q]
        if a.kin.nq == SEED_Q.size:
            seeds.append(SEED_Q)
        return seeds

    def valid_target(
        self, rng: np.random.Generator, arm: int, common: bool, seed_q: FloatArray | None
    ) -> tuple[FloatArray, FloatArray] | None:
        """A reachable, in-workspace tool pose (X_WT, q) for ``arm``, or None."""
        a = self.cell.arms[arm]
        base = a.kin.X_WB[:3, 3]
        for _ in range(MAX_TRIES):
            if common:
                p = rng.uniform(self.common_lo, self.common_hi)
                p[2] = rng.uniform(max(self.common_lo[2], base[2] + 0.12), base[2] + 0.45)
            else:  # in front of its own base (its own side of the cell)
                local = np.array(
                    [rng.uniform(0.2, 0.4), rng.uniform(-0.1, 0.1), rng.uniform(0.15, 0.45)]
                )
                p = a.kin.X_WB[:3, :3] @ local + base
            base_yaw = math.atan2(float(a.kin.X_WB[1, 0]), float(a.kin.X_WB[0, 0]))
            yaw = base_yaw + rng.uniform(-40.0, 40.0) * DEG
            rpy = np.array([rng.uniform(-10, 10) * DEG, rng.uniform(-10, 10) * DEG, yaw])
            X = tool_pose(p, rpy)
            for seed in ([seed_q] if seed_q is not None else []) + self._seeds(arm):
                res = a.kin.ik(X, seed)
                if res.q is None:
                    continue
                if self.cell.ews_violation(arm, a.kin.sphere_centres(res.q)) is not None:
                    break
                return X, res.q
        return None

    def scenario(
        self, seed: int, commands_per_arm: tuple[int, int] = (3, 6)
    ) -> tuple[dict[str, list[ProgramStep]], dict[str, FloatArray], dict[str, float]]:
        """(programs, start configurations, start times) drawn from ``seed``."""
        rng = np.random.default_rng(seed)
        cell = self.cell
        programs: dict[str, list[ProgramStep]] = {}
        q_start: dict[str, FloatArray] = {}
        starts: dict[str, float] = {}
        occupied: list[np.ndarray] = []
        for a in cell.arms:
            for _ in range(50):
                got = self.valid_target(rng, a.index, common=False, seed_q=None)
                if got is None:
                    continue
                occ = self.start_occupancy(a.index, got[1])
                if any(np.intersect1d(occ, o).size for o in occupied):
                    continue
                q_start[a.name] = got[1]
                occupied.append(occ)
                break
            else:
                # no random pose on its own side is clear of the others' starts (a small arm
                # beside a big one): start at the arm's home pose, which a cell keeps clear
                occ = self.start_occupancy(a.index, a.home_q)
                if any(np.intersect1d(occ, o).size for o in occupied):
                    raise RuntimeError(f"seed {seed}: no free start pose for {a.name}")
                q_start[a.name] = a.home_q.copy()
                occupied.append(occ)
        for a in cell.arms:
            steps: list[ProgramStep] = []
            q_prev = q_start[a.name]
            n = int(rng.integers(commands_per_arm[0], commands_per_arm[1] + 1))
            for k in range(n):
                r = rng.random()
                cid = f"{a.name}-{k}"
                cmd: Command
                if r < 0.15:
                    cmd = Gripper(cid, close=bool(rng.random() < 0.5), duration=0.3, label="G")
                elif r < 0.25:
                    cmd = Dwell(cid, float(rng.uniform(0.1, 1.0)), label="T")
                else:
                    got = self.valid_target(rng, a.index, rng.random() < COMMON_BIAS, q_prev)
                    if got is None:
                        continue
                    X = got[0]
                    try:
                        sweep = cell.sweep(a.index, q_prev, X_target=X)
                    except PathError:
                        continue
                    # where the arm really ends: the line's own last sample, which can lie
                    # whole turns of a joint away from the IK solution valid_target found, so
                    # that the next line is judged from the configuration it starts in
                    q_end = sweep.q[-1]
                    if cell.ews_violation(a.index, a.kin.sphere_centres(q_end)) is not None:
                        continue
                    cmd = PtpMove(cid, X_WT=X, label=f"P{k}")
                    q_prev = q_end
                steps.append(ProgramStep(cmd))
            programs[a.name] = steps
            starts[a.name] = float(rng.uniform(0.0, 2.0))
        return programs, q_start, starts


def _bound(config: CellConfig, programs: dict[str, list[ProgramStep]]) -> float:
    """A generous completion bound (s): everything run one after another, three times over."""
    t = config.timing
    total = 0.0
    for steps in programs.values():
        for s in steps:
            total += t.command_overhead_s
            c = s.command
            if isinstance(c, PtpMove):
                total += move_duration(1.0, t.max_speed_mm_s / 1000.0, t.accel_time_s)
            elif isinstance(c, Gripper | Dwell):
                total += c.duration
    return 3.0 * total + 30.0


CHUNK = 10
"""Scenarios per worker task when ``jobs > 1`` (progress is reported per finished chunk)."""


_worker_cell: dict[str, CellModel] = {}
"""A worker process's cell model, built once (a UR cell takes 0.7 s) and kept with its caches,
as a one-process run keeps its own."""


def _chunk(args: tuple[CellConfig, int, int, str]) -> VerifyReport:
    config, seed, n, method = args
    key = config.model_dump_json()
    cell = _worker_cell.get(key)
    if cell is None:
        _worker_cell.clear()
        cell = _worker_cell[key] = CellModel(config)
    return verify_random(config, n, seed, method=method, cell=cell)


def merge(reports: list[VerifyReport], cell: str, method: str) -> VerifyReport:
    """One report of several runs over disjoint seed ranges (failures in seed order)."""
    rep = VerifyReport(cell=cell, method=method)
    for r in reports:
        rep.scenarios += r.scenarios
        rep.commands += r.commands
        rep.collisions += r.collisions
        rep.collision_scenarios += r.collision_scenarios
        rep.invariant_violations += r.invariant_violations
        rep.stalls += r.stalls
        rep.failed_commands += r.failed_commands
        rep.deadlock_failures += r.deadlock_failures
        rep.deadlock_scenarios += r.deadlock_scenarios
        rep.deadlock_seeds.extend(r.deadlock_seeds)
        rep.failed_seeds.extend(r.failed_seeds)
        for code, n in r.failed_by_code.items():
            rep.failed_by_code[code] = rep.failed_by_code.get(code, 0) + n
        rep.strays += r.strays
        rep.returns += r.returns
        rep.displaced_scenarios += r.displaced_scenarios
        rep.displaced_seeds.extend(r.displaced_seeds)
        rep.displaced_taken += r.displaced_taken
        rep.displaced_closed += r.displaced_closed
        rep.displaced_other_seeds.extend(r.displaced_other_seeds)
        rep.min_clearance_m = min(rep.min_clearance_m, r.min_clearance_m)
        rep.sim_s += r.sim_s
        rep.failures.extend(r.failures)
    rep.failures.sort(key=lambda f: int(f["seed"]))
    rep.displaced_seeds.sort()
    rep.displaced_other_seeds.sort()
    rep.deadlock_seeds.sort()
    rep.failed_seeds.sort()
    if rep.failures:
        first = rep.failures[0]
        rep.first_failure_seed = int(first["seed"])
        rep.first_failure = str(first["what"])
    return rep


def verify_random(
    config: CellConfig,
    scenarios: int,
    seed: int,
    method: str = "allocation",
    cell: CellModel | None = None,
    progress: Any = None,
    jobs: int = 1,
) -> VerifyReport:
    """Run ``scenarios`` random scenarios (seeds ``seed``, ``seed + 1``, ...) with ``method``.

    ``jobs > 1`` runs chunks of CHUNK seeds in that many worker processes (each scenario is
    independent and deterministic in its seed, so the totals are those of one process).
    """
    if jobs > 1:
        return _verify_parallel(config, scenarios, seed, method, progress, jobs)
    cell = cell or CellModel(config)
    gen = ScenarioGenerator(cell)
    rep = VerifyReport(cell=config.name, method=method)
    t0 = time.perf_counter()
    for i in range(scenarios):
        s = seed + i
        programs, q_start, starts = gen.scenario(s)
        res = run_programs(
            config,
            cell,
            make_method(method),
            programs,
            q_start,
            start_times=starts,
            t_max=_bound(config, programs),
        )
        rep.scenarios += 1
        rep.commands += res.commands_done
        rep.collisions += res.collisions
        rep.collision_scenarios += res.collisions > 0
        rep.invariant_violations += res.invariant_violations
        rep.failed_commands += len(res.failed)
        if res.failed:
            rep.failed_seeds.append(s)
        for code in res.failed_codes:
            rep.failed_by_code[code] = rep.failed_by_code.get(code, 0) + 1
        rep.strays += res.strays
        rep.deadlock_failures += res.deadlock_failures
        if res.deadlock_failures:
            rep.deadlock_scenarios += 1
            rep.deadlock_seeds.append(s)
        rep.returns += res.returns
        if res.displaced_at_end:
            rep.displaced_scenarios += 1
            rep.displaced_seeds.append(s)
            taken = all(TAKEN in d for d in res.displaced_at_end)
            closed = not taken and all(TAKEN in d or CLOSED in d for d in res.displaced_at_end)
            rep.displaced_taken += taken
            rep.displaced_closed += closed
            if not taken and not closed:
                rep.displaced_other_seeds.append(s)
        stalled = not res.completed
        rep.stalls += stalled
        rep.sim_s += res.makespan
        rep.min_clearance_m = min(rep.min_clearance_m, res.min_clearance_m)
        bad = (res.collisions > 0 and method != "none") or res.invariant_violations or stalled
        if bad:
            what = (
                f"collisions={res.collisions} invariant_violations={res.invariant_violations} "
                f"stalled={stalled} {res.first_violation}"
            )
            rep.failures.append({"seed": s, "what": what})
            if rep.first_failure_seed is None:
                rep.first_failure_seed = s
                rep.first_failure = what
        if progress is not None:
            progress(i + 1, rep)
    rep.wall_s = time.perf_counter() - t0
    return rep


def _verify_parallel(
    config: CellConfig, scenarios: int, seed: int, method: str, progress: Any, jobs: int
) -> VerifyReport:
    t0 = time.perf_counter()
    tasks = [
        (config, s, min(CHUNK, seed + scenarios - s), method)
        for s in range(seed, seed + scenarios, CHUNK)
    ]
    done: list[VerifyReport] = []
    ctx = multiprocessing.get_context("spawn")  # no inherited event loops or caches
    with ctx.Pool(jobs) as pool:
        for r in pool.imap_unordered(_chunk, tasks):
            done.append(r)
            if progress is not None:
                progress(sum(d.scenarios for d in done), merge(done, config.name, method))
    rep = merge(done, config.name, method)
    rep.wall_s = time.perf_counter() - t0
    return rep


def trace_scenario(
    config: CellConfig,
    cell_path: str | Path,
    seed: int,
    out: str | Path,
    method: str = "allocation",
    cell: CellModel | None = None,
) -> RunResult:
    """Run the scenario of ``seed`` once more, writing its trace to ``out``
    (:mod:`cospace.server.harness.trace`); the run's result (the same as in the verification:
    runs are deterministic in their seed)."""
    cell = cell or CellModel(config)
    programs, q_start, starts = ScenarioGenerator(cell).scenario(seed)
    with TraceWriter(out, config, cell_path, method=method, seed=seed) as tw:
        return run_programs(
            config,
            cell,
            make_method(method),
            programs,
            q_start,
            start_times=starts,
            t_max=_bound(config, programs),
            on_action=tw.on_action,
            on_step=tw.on_step,
        )
