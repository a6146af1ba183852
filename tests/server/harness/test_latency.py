"""`cospace bench latency` is a benchmark: this only checks that it runs and reports its keys."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cospace.server.cli import main
from cospace.server.core.cell_model import CellModel
from cospace.server.harness.bench_conditions import Conditions


def test_bench_latency_json_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "latency", "--json", "--repeat", "5", "--moves", "5"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("admission_us", "feedback_us", "deadlock_us", "relay_us", "guarded_feedback_us"):
        assert set(out[key]) == {"p50", "p99", "max"}
    assert set(out["detail"]["guarded"]) == {"feedback_us", "other_feedback_us"}
    assert "partial movement authority" in out["conditions"]["guarded"]
    assert "relay_asyncio_2_clients" in out["detail"]
    cond = out["conditions"]
    assert len(cond["load_average"]) == 3 and cond["cpus"] >= 1
    assert cond["reference_before_us"] > 0 and cond["reference_after_us"] > 0
    assert cond["cell_load_s"] > 0 and "emptied" in cond["cold"]


def test_bench_latency_text_says_how_it_was_taken(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "latency", "--repeat", "3", "--moves", "3"]) == 0
    out = capsys.readouterr().out
    assert "load average" in out and "reference kernel" in out and "p99/ref" in out
    assert "cell_load_s" in out


def test_cold_admission_empties_sweep_and_occupancy_caches(paper_cell: CellModel) -> None:
    """What ``cold`` means: no sweep and no occupancy is left for the next submit to reuse."""
    kin = paper_cell.arms[0].kin
    q = np.array([0.0, 0.3, -0.3, 0.0, -1.2, 0.0])
    paper_cell.occupancy(0, q)
    paper_cell.rest(0, q)
    paper_cell.sweep(0, q, q_target=q + 0.05)
    assert paper_cell.cached_occupancy(0, q) is not None
    paper_cell.clear_caches()
    assert paper_cell.cached_occupancy(0, q) is None
    assert not paper_cell._sweep_cache
    assert kin.nq == 6


def test_reference_kernel_is_timed() -> None:
    c = Conditions.start()
    assert c.reference_before_us > 0 and c.reference_after_us is None
    c.finish()
    assert c.reference_after_us is not None and c.reference_us > 0
    assert c.ratio(c.reference_us) == pytest.approx(1.0)
    assert "load average" in c.lines()[0]


def test_bench_latency_with_view_measures_both_and_says_how(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``--with-view`` (the view's cost to the daemon): a relay figure without and one with a
    live ``cospace view`` process per round, and the conditions they were taken in."""
    args = ["bench", "latency", "--with-view", "--moves", "10", "--rounds", "1", "--json"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("without_view", "with_view"):
        assert len(out[key]) == 1 and set(out[key][0]) == {"p50", "p99", "max"}, out[key]
        assert 0 < out[key][0]["p50"] <= out[key][0]["p99"] <= out[key][0]["max"]
    assert len(out["conditions"]["load_average"]) == 3
    rates = out["observer_queries_per_s"]
    assert len(rates["without_view"]) == len(rates["with_view"]) == 1
    assert min(rates["without_view"] + rates["with_view"]) > 0, rates


def test_the_relay_is_measured_past_the_cells_request_rate_limit(paper_cell: CellModel) -> None:
    """The relay's application sends a move a millisecond and its observers query as fast as
    they are answered, both past ``network.max_requests_per_s``: the bench's daemon lifts the
    limit, or the moves past the bucket would be refused and the bench would time out (as
    ``--moves 300`` once did with the paper cell's 200 per second)."""
    from cospace.server.harness.latency import daemon_relay_latency, run_relay

    net = paper_cell.config.network.model_copy(update={"max_requests_per_s": 2.0})
    config = paper_cell.config.model_copy(update={"network": net})
    rates: list[float] = []

    async def main() -> dict[str, float]:
        return await daemon_relay_latency(config, paper_cell, clients=2, moves=12, load_rate=rates)

    got = run_relay("uvloop", main)
    assert 0 < got["p50"] <= got["p99"] <= got["max"]
    assert rates and rates[0] > 2.0, rates  # the observer kept asking past its 2 per second


def test_the_guarded_feedback_figure_times_reports_under_a_partial_authority(
    paper_cell: CellModel,
) -> None:
    """The figure is taken on Table 3 twice under ``guarded``: timing its reports changes
    nothing of the run (the same makespan as ``bench table4``'s guarded row), and only some of
    them are made under a partial movement authority (entering space still being left)."""
    from cospace.server.harness.guard_latency import guarded_feedback_latencies

    got = guarded_feedback_latencies(paper_cell.config, paper_cell)
    assert got["makespan_s"] == pytest.approx(31.89, abs=0.01)
    assert 0 < got["guarded_reports"] < got["other_reports"]
    for key in ("guarded_feedback_us", "other_feedback_us"):
        assert 0 < got[key]["p50"] <= got[key]["p99"] <= got[key]["max"]
