"""`cospace bench latency` is a benchmark: this only checks that it runs and reports its keys."""

from __future__ import annotations

import json

import pytest

from cospace.server.cli import main


def test_bench_latency_json_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "latency", "--json", "--repeat", "5", "--moves", "5"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("admission_us", "feedback_us", "deadlock_us", "relay_us"):
        assert set(out[key]) == {"p50", "p99", "max"}
    assert "relay_asyncio_2_clients" in out["detail"]
