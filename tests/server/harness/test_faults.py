"""The fault matrix (server.harness.faults): a small matrix, one short run per fault.

Link faults must keep every promise (no collision, no invariant violation, nothing lost); a
frozen feedback must be held within the watchdog bound; a controller that leaves the modelled
path must be caught (``left_reservation``, all releases held) within one feedback period of
its true occupancy leaving its reservation, without a collision."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cospace.server.cli import main
from cospace.server.core.cell_model import CellModel
from cospace.server.harness.faults import (
    FaultRow,
    all_kept,
    default_specs,
    fault_matrix,
    format_table,
    is_off_path,
)


@pytest.fixture(scope="module")
def rows(paper_cell: CellModel) -> list[FaultRow]:
    return fault_matrix(paper_cell.config, 1, 1, commands_per_arm=(2, 3), cell=paper_cell)


def test_every_fault_keeps_the_safety_promises(rows: list[FaultRow], paper_cell: CellModel) -> None:
    assert [r.fault for r in rows] == [s.name for s in default_specs(paper_cell.config)]
    for r in rows:
        assert r.runs == 1 and r.accepted > 0, r.fault
        assert r.collisions == 0, r.as_json()
        if not is_off_path(r):  # an off-path controller leaves its reservation by itself
            assert r.invariant_violations == 0, r.as_json()
        # every accepted command is done, failed with a reason, or held by an active fault
        assert r.lost == 0, r.as_json()
        assert r.done + r.failed + r.held == r.accepted, r.as_json()
        assert all(reason.strip() for reason in r.failure_reasons)


def test_faultless_rows_complete(rows: list[FaultRow]) -> None:
    by = {r.fault: r for r in rows}
    for name in (
        "delay 0 ms",
        "delay 50 ms",
        "delay 1000 ms",
        "drop 10 %",
        "duplicate 30 %",
        "reorder",
        "freeze 2 s",
    ):
        assert by[name].stalls == 0 and by[name].done == by[name].accepted, by[name].as_json()
        assert not by[name].latched, by[name].as_json()
    assert all_kept(rows)


def test_freeze_is_followed_by_a_hold(rows: list[FaultRow]) -> None:
    r = next(r for r in rows if r.fault.startswith("freeze"))
    assert r.unheld_freezes == 0 and r.first_hold_s is not None, r.as_json()


def test_freeze_raises_stale_feedback_within_the_watchdog_bound(
    rows: list[FaultRow], paper_cell: CellModel
) -> None:
    """From the first instant the arm really moves under frozen reports (ground truth)."""
    t = paper_cell.config.timing
    r = next(r for r in rows if r.fault.startswith("freeze"))
    assert r.hold_s is not None, r.as_json()
    assert r.hold_s <= t.stale_feedback_s + t.feedback_period_s + t.sampling_period_s
    assert r.hold_codes == ["stale_feedback"]


def test_off_path_controller_is_caught_within_a_feedback_period(
    rows: list[FaultRow], paper_cell: CellModel
) -> None:
    t = paper_cell.config.timing
    off = [r for r in rows if is_off_path(r)]
    assert [r.fault for r in off] == [
        "off-path: joint interpolation",
        "off-path: 30 mm pose error",
    ]
    for r in off:
        assert r.departures == 1 and r.undetected == 0, r.as_json()
        assert r.first_hold_s is not None, r.as_json()
        assert r.first_hold_s <= t.feedback_period_s + t.sampling_period_s, r.as_json()
        assert r.collisions == 0 and r.lost == 0, r.as_json()
        # the fault is latched and holds every release: the rest is held, not lost
        assert r.latched and r.held > 0, r.as_json()


def test_table_and_json(rows: list[FaultRow]) -> None:
    table = format_table(rows)
    assert table.count("\n") == len(rows) + 1 and "| lost |" in table
    out = json.loads(json.dumps([r.as_json() for r in rows]))
    assert {"fault", "runs", "accepted", "done", "failed", "lost", "collisions"} <= set(out[0])


def test_cli_rejects_a_bad_cell(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("not = [valid")
    assert main(["verify", "faults", "--cell", str(bad), "--runs", "1"]) != 0
