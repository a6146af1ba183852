"""Hostile input against a live daemon (tests/fuzz/live_daemon.py), in CI at small size:

- coverage-guided with atheris (libFuzzer), in a subprocess: ``-runs`` inputs from a seed
  corpus covering every kind of hostile input; any failed check is a crash (non-zero exit);
- byte-level with Hypothesis, in process (runs where atheris is not installed, too).

Each input goes on a fresh connection; after each: an answer or a deliberate close, nothing
logged at ERROR, no unhandled loop exception; every few inputs a bystander session (arm2's
application, connected throughout) is served; at the end its command still runs, the fuzz
sessions are gone, memory grew by less than 64 MiB and the arms never collided.
Longer campaigns: ``python -m tests.fuzz.atheris_daemon -runs=100000 -max_len=2048
-len_control=0 -seed_corpus=CORPUS CORPUS``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.fuzz.live_daemon import TEMPLATES, LiveDaemon

REPO = Path(__file__).resolve().parents[2]
ATHERIS_RUNS = 2000
HYPOTHESIS_EXAMPLES = 300


def test_atheris_against_a_live_daemon(tmp_path: Path) -> None:
    pytest.importorskip("atheris")
    corpus = tmp_path / "corpus"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "tests.fuzz.atheris_daemon",
            f"-runs={ATHERIS_RUNS}",
            "-seed=1",
            "-max_len=2048",
            "-len_control=0",
            f"-seed_corpus={corpus}",
            f"-artifact_prefix={tmp_path}/",
            str(corpus),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    summaries = [
        json.loads(ln.split(" ", 1)[1]) for ln in out.splitlines() if ln.startswith("FUZZ-SUMMARY ")
    ]
    assert summaries and summaries[-1]["inputs"] >= ATHERIS_RUNS, out[-2000:]
    last = summaries[-1]
    assert last["sessions_left"] == 1 and last["collisions"] == 0, last


hostile = st.one_of(
    st.binary(max_size=700),
    st.tuples(st.integers(0, 20), st.sampled_from(TEMPLATES), st.binary(max_size=40)).map(
        lambda t: bytes([t[0], t[2][:1][0] if t[2] else 0, len(t[2])]) + t[1] + t[2]
    ),
    st.tuples(st.integers(0, 20), st.binary(min_size=1, max_size=8)).map(
        lambda t: bytes([t[0]]) + t[1]
    ),
)
"""Raw bytes, and bytes that pick a mode and a template of :func:`hostile_input`."""


def test_hypothesis_bytes_against_a_live_daemon() -> None:
    live = LiveDaemon().start()
    try:

        @settings(
            max_examples=HYPOTHESIS_EXAMPLES,
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
        )
        @given(hostile)
        def attack(data: bytes) -> None:
            live.attack(data)

        attack()
        summary = live.finish()
        assert summary["inputs"] >= HYPOTHESIS_EXAMPLES
        assert summary["sessions_left"] == 1 and summary["collisions"] == 0, summary
    finally:
        live.stop()
