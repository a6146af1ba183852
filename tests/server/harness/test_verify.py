"""Randomised ground-truth verification: the planner never lets arms collide, and the check
itself can fail (without avoidance it sees collisions)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cospace.protocol.commands import PtpMove
from cospace.robots.cell import load_cell
from cospace.server.cli import main
from cospace.server.harness.lockstep_run import ProgramStep
from cospace.server.harness.verify import ScenarioGenerator, VerifyReport, verify_random

from ..core.test_limits_between import SEED_308

CELLS = Path(__file__).resolve().parents[3] / "deploy" / "cells"


def test_method2_on_the_paper_cell_never_collides(paper_cell) -> None:  # type: ignore[no-untyped-def]
    rep = verify_random(paper_cell.config, 6, 1000, method="allocation", cell=paper_cell)
    assert rep.scenarios == 6 and rep.commands > 30
    assert rep.collisions == 0
    assert rep.invariant_violations == 0
    assert rep.stalls == 0
    assert rep.first_failure_seed is None
    assert rep.min_clearance_m > 0


def test_without_avoidance_the_same_streams_collide(paper_cell) -> None:  # type: ignore[no-untyped-def]
    rep = verify_random(paper_cell.config, 6, 7, method="none", cell=paper_cell)
    assert rep.collisions > 0, "the ground-truth check must be able to fail"
    assert rep.min_clearance_m < 0


def test_scenarios_are_reproducible_from_their_seed(paper_cell) -> None:  # type: ignore[no-untyped-def]
    gen = ScenarioGenerator(paper_cell)
    a = gen.scenario(42)
    b = gen.scenario(42)
    assert [s.command.id for s in a[0]["arm1"]] == [s.command.id for s in b[0]["arm1"]]
    for arm in a[1]:
        assert (a[1][arm] == b[1][arm]).all()


@pytest.mark.parametrize("cell_name", ["three_arms", "four_arms"])
def test_other_cells_never_collide(cell_name: str) -> None:
    rep = verify_random(load_cell(CELLS / f"{cell_name}.toml"), 1, 5, method="allocation")
    assert rep.collisions == 0 and rep.invariant_violations == 0 and rep.stalls == 0


def _clean(rep: VerifyReport) -> None:
    assert rep.collisions == 0, rep.failures
    assert rep.invariant_violations == 0, rep.failures
    assert rep.stalls == 0, rep.failures
    assert rep.first_failure_seed is None


@pytest.mark.parametrize("first_seed", [20_000, 20_050])
def test_a_hundred_paper_scenarios_are_clean(paper_cell, first_seed: int) -> None:  # type: ignore[no-untyped-def]
    """The CI share of the 10 000-scenario run (README, "Verification"), 100 scenarios in two
    parts the test workers share: collisions, invariants and stalls all zero."""
    rep = verify_random(paper_cell.config, 50, first_seed, method="allocation", cell=paper_cell)
    assert rep.scenarios == 50 and rep.commands > 250
    _clean(rep)


@pytest.mark.parametrize(
    ("cell_name", "n", "seed"),
    [("three_arms", 12, 30_000), ("four_arms", 12, 30_000), ("ur_pair", 8, 30_000)],
)
def test_the_other_cells_scenarios_are_clean(cell_name: str, n: int, seed: int) -> None:
    rep = verify_random(load_cell(CELLS / f"{cell_name}.toml"), n, seed, method="allocation")
    assert rep.scenarios == n
    _clean(rep)


@pytest.mark.parametrize(
    ("cell_name", "seed"),
    [
        # an idle arm stepped 125 mm off the waiter's way and straight back onto it, six times
        # (candidates were judged against what it held, not against all the waiter needs)
        ("paper", 24),
        # an arm reaching across the cell: no axis step frees the way, every joint line home
        # crosses the other arm's own workspace; the waiter steps back to clear its way out
        ("paper", 37),
        ("paper", 259),
        # two waiting arms side by side: any departure seemed to touch the other (half-chord
        # inflation of the first segment); step-asides are refined at both ends
        ("paper", 276),
        # partial axis steps judged by plain occupancy against a held set with its 0.5 mm
        # standing shell: 25 mm out and back three times, then a deadlock failure
        ("paper", 292),
        # a UR5 beside a UR3: its way home starts in the waiter's elements; the waiter retreats
        ("ur_pair", 9),
        # not a stall: an arm standing after a step-aside, 6e-7 rad from its modelled end, had
        # one element more than it held for 8 s (the standing reservation keeps a 0.5 mm shell)
        ("four_arms", 187),
    ],
)
def test_scenarios_that_once_failed_are_clean(cell_name: str, seed: int) -> None:
    rep = verify_random(load_cell(CELLS / f"{cell_name}.toml"), 1, seed, method="allocation")
    _clean(rep)
    assert rep.commands > 0


def test_cli_json(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["verify", "random", "--scenarios", "2", "--seed", "3", "--json"])
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert "2/2 scenarios" in captured.err  # progress on stderr, JSON alone on stdout
    assert out["failure_seeds"] == []
    for key in (
        "scenarios",
        "commands",
        "collisions",
        "invariant_violations",
        "stalls",
        "min_clearance_mm",
        "first_failure_seed",
        "deadlock_failures",
        "deadlock_scenarios",
        "deadlock_seeds",
        "failed_seeds",
        "failed_by_code",
        "strays",
        "returns",
        "displaced_scenarios",
        "displaced_seeds",
    ):
        assert key in out
    assert code == 0 and out["collisions"] == 0


def test_worker_processes_give_the_totals_of_one_process(paper_cell) -> None:  # type: ignore[no-untyped-def]
    """``--jobs``: seed chunks in worker processes add up to the single-process run."""
    one = verify_random(paper_cell.config, 12, 500, method="allocation", cell=paper_cell)
    two = verify_random(paper_cell.config, 12, 500, method="allocation", jobs=2)
    a, b = one.as_json(), two.as_json()
    for key in (
        "scenarios",
        "commands",
        "collisions",
        "invariant_violations",
        "stalls",
        "failed_seeds",
        "failed_by_code",
        "strays",
    ):
        assert a[key] == b[key], key
    assert a["min_clearance_mm"] == b["min_clearance_mm"]
    assert a["failure_seeds"] == b["failure_seeds"]


def test_failed_commands_are_counted_by_code_with_their_seeds(  # type: ignore[no-untyped-def]
    paper_cell, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A target the path model refuses at release (joint 4 passes its limit along the line,
    the line of paper seed 308 before the generator learnt to refuse it) is counted as
    ``unreachable``, apart from deadlocks and controller failures, with its seed."""
    q0, X_BT = (np.array(v) for v in SEED_308)
    arm2 = paper_cell.arms[paper_cell.arm_index("arm2")]
    programs = {"arm1": [], "arm2": [ProgramStep(PtpMove("arm2-0", X_WT=arm2.kin.X_WB @ X_BT))]}
    q_start = {"arm1": paper_cell.arms[0].home_q.copy(), "arm2": q0}
    monkeypatch.setattr(
        ScenarioGenerator,
        "scenario",
        lambda self, seed: (programs, q_start, {"arm1": 0.0, "arm2": 0.0}),
    )
    rep = verify_random(paper_cell.config, 1, 308, method="guarded", cell=paper_cell)
    assert rep.failed_commands == 1 == sum(rep.failed_by_code.values())
    assert rep.failed_by_code == {"unreachable": 1}
    assert rep.failed_seeds == [308] and rep.strays == 0


@pytest.mark.parametrize(("seed", "arm"), [(2876, "arm1"), (1053, "arm2"), (91, "arm2")])
def test_each_generated_line_is_valid_from_where_the_line_before_ends(  # type: ignore[no-untyped-def]
    paper_cell, seed: int, arm: str
) -> None:
    """The generator judges each line from the configuration the arm ends the line before in
    (its last sample), not from an IK solution of that target: those seeds' lines were
    generated valid from an IK solution a whole turn of joint 6 (or a wrist flip) away from
    where the arm stood, and failed as ``unreachable``."""
    programs, q_start, _ = ScenarioGenerator(paper_cell).scenario(seed)
    index = paper_cell.arm_index(arm)
    q = q_start[arm]
    moves = 0
    for step in programs[arm]:
        if isinstance(step.command, PtpMove):
            q = paper_cell.sweep(index, q, X_target=step.command.X_WT).q[-1]  # never raises
            moves += 1
    assert moves >= 2


@pytest.mark.parametrize("seed", [37, 251394])
def test_arms_moved_aside_end_at_their_last_commanded_pose(paper_cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    """allocation seeds once displaced at the end.  Seed 37: arm2 steps aside on its tool line
    and every joint line back leaves its workspace, so the planner took the displaced pose for
    its own (1.064 rad off); the way it came now counts as a way back
    (``put_back.retrace_way``).  Seed 251394: the line back and the ways toward home were held
    by arm1 standing at its own last commanded pose (0.670 rad off, and a command failed in a
    deadlock); it now goes back through sampled poses (``put_back.sampled_way``)."""
    rep = verify_random(paper_cell.config, 1, seed, method="allocation", cell=paper_cell)
    assert rep.displaced_scenarios == 0 and rep.returns > 0
    assert rep.collisions == 0 and rep.invariant_violations == 0 and rep.stalls == 0


def test_a_pose_hemmed_in_by_a_standing_arm_is_counted_apart(paper_cell) -> None:  # type: ignore[no-untyped-def]
    """allocation seed 58: arm2 steps aside 0.156 rad and arm1 comes to stand 38 mm beside its
    put pose (their occupancies disjoint, so it is not taken); every line into it that the
    planner sweeps meets arm1 (25 mm elements).  Counted as ``displaced_closed``, not left
    among the displaced scenarios nobody explains."""
    rep = verify_random(paper_cell.config, 1, 58, method="allocation", cell=paper_cell)
    assert rep.displaced_scenarios == 1 and rep.displaced_taken == 0
    assert rep.displaced_closed == 1 and rep.displaced_other_seeds == []
