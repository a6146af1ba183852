"""The TCP fault matrix (server.harness.tcp_faults), socket faults in process: a link cut
mid-motion and restored, an application leaving with commands queued.  (Its SIGKILL row is
tests/integration/test_recovery.py.)"""

from __future__ import annotations

import asyncio
from pathlib import Path

from cospace.robots.cell import CellConfig
from cospace.server.cli import main
from cospace.server.core.cell_model import CellModel
from cospace.server.harness.tcp_faults import (
    FAULTS,
    TcpRow,
    all_kept,
    app_disconnect_run,
    format_tcp_table,
    link_cut_run,
)

HOLD_BOUND_S = 0.25
"""Wall seconds from a socket fault to the planner holding (a generous bound on 2 busy cores;
measured: a few ms)."""


def test_link_cut_and_app_disconnect_rows(paper_cell: CellConfig, cell_model: CellModel) -> None:
    async def both() -> list[TcpRow]:
        rows = [TcpRow(FAULTS[0]), TcpRow(FAULTS[1])]
        rows[0].add(await link_cut_run(paper_cell, cell_model, 5.0))
        rows[1].add(await app_disconnect_run(paper_cell, cell_model, 5.0))
        return rows

    rows = asyncio.run(both())
    for r in rows:
        assert r.runs == 1 and r.accepted >= 3, r.as_json()
        assert r.lost == 0 and r.collisions == 0 and not r.problems, r.as_json()
        assert r.done + r.failed == r.accepted, r.as_json()
        assert r.holds and max(r.holds) < HOLD_BOUND_S, r.as_json()
    cut, gone = rows
    assert cut.failed == 1 and cut.reasons == ["controller link lost"]
    assert gone.failed == 3 and gone.reasons == ["application disconnected"]
    assert all_kept(rows)
    assert format_tcp_table(rows).count("\n") == 3


def test_cli_rejects_a_bad_cell(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("not = [valid")
    assert main(["verify", "tcp", "--cell", str(bad), "--runs", "1"]) != 0
