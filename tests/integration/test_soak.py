"""``cospace verify soak --minutes 0.25`` (issue 13, item 4): a real ``cospace sim`` + ``cospace
serve`` on loopback for 15 s of load: both arms' applications moving through Table 3 with task
markers (arm2's leaving with commands queued), watching and querying observers, every hostile
attack class from a child process, a controller link cut at the relay and restored.  Every
criterion must be reported and hold: the daemon's RSS growth < 10 MiB, its fds, asyncio tasks
and sessions back to their baseline, every accepted command ended, 0 collisions, no traceback.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from cospace.server.harness.hostile import ATTACKS, RSS_BOUND_KB


def test_verify_soak_short(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "cospace.server.cli", "verify", "soak", "--minutes", "0.25",
         "--json", "--workdir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=180,
    )  # fmt: skip
    assert proc.stdout.strip(), proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    logs = (tmp_path / "serve.log").read_text(errors="replace")[-3000:]
    base = r["baseline"]
    # the criteria, each reported
    assert r["rss_growth_kb"] == r["rss_kb"]["last"] - base["rss_kb"] < RSS_BOUND_KB, r
    assert r["fds"]["last"] <= base["fds"] < r["fds"]["max"], r  # clients came and went
    assert r["tasks"]["last"] <= base["tasks"] < r["tasks"]["max"], r
    assert r["sessions"]["last"] == base["sessions"] == 0, r
    assert r["samples"] >= 4, r
    for key in ("rss_kb", "fds", "tasks"):
        assert set(r[key]) == {"first", "last", "max", "slope_per_min"}, r[key]
    c = r["commands"]
    assert c["outstanding"] == 0 and c["accepted"] == c["ended"] == c["done"] + c["failed"], c
    assert all(a["done"] >= 1 for a in c["per_arm"].values()), c
    assert r["applications"]["disconnects_with_queue"] >= 1, r["applications"]
    assert r["applications"]["task_markers"]["arm1"] >= 2, r["applications"]
    assert sum(r["link_faults"]["cuts"].values()) >= 1, r["link_faults"]
    assert not r["link_faults"]["not_reconnected"], r["link_faults"]
    assert list(r["hostile"]["runs"]) == list(ATTACKS), r["hostile"]
    assert not r["hostile"]["errors"], r["hostile"]
    for name, o in r["observers"].items():
        if name.startswith("query"):
            assert o["queries_ok"] > 0 and o["queries_failed"] == 0, (name, o)
        else:
            assert o["events"] > 0 and o["dropped_events"] == 0, (name, o)
    assert r["collisions"] == 0
    assert r["tracebacks_in_daemon_log"] == 0 and r["daemon_exit"] == 0, logs
    assert r["ok"] and not r["problems"], (r["problems"], logs)
    assert proc.returncode == 0
