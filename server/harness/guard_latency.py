"""The guard's own latencies (``cospace bench latency``): measured, not asserted.

- ``guarded_feedback_us`` (:func:`guarded_feedback_latencies`): ``Planner.feedback`` of an arm
  moving under a partial movement authority — entering space another arm is still leaving, so
  the guarded method takes over the elements the report freed, extends and renews the
  authority and runs the guard on it — timed on every such report of the paper's Table 3 run
  twice under ``guarded`` in the lockstep simulator (the real workload, not a synthetic one);
  ``other_feedback_us``: the same run's other reports, for comparison.  A command's sweep is
  computed when it is submitted, so a report that releases the other arm's next command does not
  pay for it; the bench takes the second of two runs (the first pays for the process's first
  calls).

Each figure is ``{"p50", "p99", "max"}`` in microseconds, with the number of samples.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from cospace.clients.scenarios.table3 import table3_program
from cospace.robots.cell import CellConfig
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import make_method
from cospace.server.core.methods.guarded import Guarded
from cospace.server.core.planner import Planner
from cospace.server.harness.latency import stats
from cospace.server.harness.lockstep_run import run_programs
from cospace.server.harness.scenario_setup import moves, start_configuration
from cospace.sim_backend.lockstep import LockstepSim


def guarded_feedback_latencies(config: CellConfig, cell: CellModel) -> dict[str, Any]:
    """Feedback update latencies (µs) of Table 3 twice under ``guarded`` (module docstring):
    ``{"guarded_feedback_us", "other_feedback_us": Stats, "guarded_reports", "other_reports":
    int, "makespan_s": float}``."""
    method = make_method("guarded")
    assert isinstance(method, Guarded)
    arms = [a.name for a in config.arms[:2]]
    programs = {a: moves(a, table3_program(a)) for a in arms}
    q_start = {a: start_configuration(cell, a, table3_program(a)[0][1]) for a in arms}
    partial: list[float] = []
    other: list[float] = []
    wrapped: list[Planner] = []

    def timing(feedback: Callable[..., Any], planner: Planner) -> Callable[..., Any]:
        def timed(arm: str, *args: Any, **kwargs: Any) -> Any:
            auth = method.authority_of(planner.arm(arm).index)
            t0 = time.perf_counter_ns()
            out = feedback(arm, *args, **kwargs)
            us = (time.perf_counter_ns() - t0) / 1e3
            (partial if auth is not None and not auth.complete else other).append(us)
            return out

        return timed

    def on_step(now: float, sim: LockstepSim, planner: Planner) -> bool:
        if not wrapped:  # the planner's own reports from here on go through the timer
            planner.feedback = timing(planner.feedback, planner)  # type: ignore[method-assign]
            wrapped.append(planner)
        return False

    result = run_programs(config, cell, method, programs, q_start, on_step=on_step)
    if not result.completed or not partial:
        raise RuntimeError("Table 3 under guarded ran no report under a partial authority")
    return {
        "guarded_feedback_us": stats(partial),
        "other_feedback_us": stats(other),
        "guarded_reports": len(partial),
        "other_reports": len(other),
        "makespan_s": round(result.makespan, 3),
    }
