"""Declared stopping data (robots/stopping.py): validation with named fields, interpolation that
never under-estimates a convex stopping distance, units matching the arm's path model."""

from __future__ import annotations

import tomllib
from typing import Any

import pytest
from pydantic import ValidationError

from cospace.deploy import PAPER_CELL
from cospace.robots.cell import CellFileError, load_cell, parse_cell
from cospace.robots.stopping import StopData

PAPER = {
    "hold_latency_s": 0.1,
    "speed_fraction": [0.2, 0.5, 1.0],
    "stop_time_s": [1.0, 1.0, 1.0],
    "stop_distance_mm": [10.0, 25.0, 50.0],
}


def test_the_paper_cell_declares_the_pinned_stop_data() -> None:
    for arm in load_cell(PAPER_CELL).arms:
        assert arm.stop is not None
        assert arm.stop.hold_latency_s == 0.1
        assert [arm.stop.time(f) for f in (0.05, 0.2, 0.7, 1.0)] == [1.0] * 4
        assert arm.stop.distance(1.0) == pytest.approx(0.050)
        assert arm.stop.distance(0.2) == pytest.approx(0.010)  # 5x a constant deceleration's
        assert arm.emulated_stop is None


def test_interpolation_is_conservative_for_a_constant_deceleration() -> None:
    """Points of d = v^2 / 2a (a = 100 mm/s^2, 100 mm/s): chords over a convex curve."""
    fr = [0.25, 0.5, 1.0]
    data = StopData(
        hold_latency_s=0.05,
        speed_fraction=fr,
        stop_time_s=[f * 1.0 for f in fr],
        stop_distance_mm=[(100 * f) ** 2 / 200 for f in fr],
    )
    for i in range(1, 101):
        f = i / 100
        assert data.distance(f) >= ((100 * f) ** 2 / 200) * 1e-3 - 1e-12


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"speed_fraction": [0.5, 0.2, 1.0]}, "strictly increasing"),
        ({"speed_fraction": [0.2, 0.5, 0.9]}, "must end at 1.0"),
        ({"stop_time_s": [1.0, 1.0]}, "stop_time_s needs 3 entries"),
        ({"stop_distance_mm": [10.0, 5.0, 50.0]}, "must not decrease"),
        ({"stop_distance_deg": [1.0, 2.0, 3.0]}, "exactly one of"),
        ({"hold_latency_s": -0.1}, "hold_latency_s"),
        ({"stop_time_s": [1.0, float("nan"), 1.0]}, "stop_time_s"),
    ],
)
def test_bad_stop_data_is_refused_naming_the_field(change: dict[str, Any], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        StopData.model_validate({**PAPER, **change})


def test_the_distance_unit_must_match_the_path_model() -> None:
    data = tomllib.loads(PAPER_CELL.read_text(encoding="utf-8"))
    data["arms"][1]["path_model"] = "joint"
    with pytest.raises(CellFileError, match=r"arms\.1.*stop_distance_deg"):
        parse_cell(data, "variant")
    data["arms"][1]["stop"] = {**PAPER, "stop_distance_mm": None, "stop_distance_deg": [2, 5, 9]}
    assert parse_cell(data, "variant").arms[1].stop.distance(1.0) == pytest.approx(0.15708, 1e-4)
