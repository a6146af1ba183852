"""Restart and recovery: the daemon killed mid-motion and started again.

- In process, with scripted controllers (deterministic): a journal left by a killed run; the
  new daemon is ``recovering`` (``getStatus``, ``getState`` bit 0x10, a ``recovering`` fault
  event), releases nothing while an arm is still moving, reports the old run's commands as
  failed ``daemon_restarted`` to each arm's application at its ``hello`` (and to observers),
  then runs normally once every arm is read back standing.
- With real processes: ``cospace sim`` and ``cospace serve`` as subprocesses, the daemon
  SIGKILLed while an arm moves and started again
  (``cospace.server.harness.tcp_faults.sigkill_run``): no collision, every command accepted before
  the kill ends done or failed with a reason, every arm read back before the first release after
  the restart.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from cospace.deploy import PAPER_CELL
from cospace.protocol.codes import STATE_RECOVERING
from cospace.server.daemon.journal import CommandJournal, Entry
from cospace.server.harness.tcp_faults import sigkill_run

from .conftest import TIMEOUT_S, FakeController, Rig, is_event


def killed_run_journal(path: Path) -> None:
    """A journal as a run killed mid-motion leaves it: arm1's move released, arm2's queued."""
    j = CommandJournal(path, boot="old-run")
    j.open()
    j.accepted(Entry("old-run", "arm1", "s1:7", 7, 1, "movePTPCartesianAbs", 1.0))
    j.accepted(Entry("old-run", "arm2", "s2:8", "eight", 2, "dwell", 2.0))
    j.accepted(Entry("old-run", "arm2", "s2:9", 9, 2, "dwell", 3.0))
    j.released("arm1", "s1:7")
    j.ended("arm2", "s2:9", "done")
    j.close()  # no clean stop: killed


@pytest.mark.asyncio
async def test_recovery_holds_until_every_arm_is_read_back_standing(
    fakes: dict[str, FakeController], rig_factory: Callable[..., Rig], tmp_path: Path
) -> None:
    journal = tmp_path / "journal.jsonl"
    killed_run_journal(journal)
    fakes["arm1"].moving = True  # still finishing the old run's motion
    rig = rig_factory(speed=1.0, daemon_kw={"journal": str(journal)})
    await rig.start({arm: ("127.0.0.1", f.port) for arm, f in fakes.items()}, wait_ready=False)
    rec = await rig.recorder()
    obs1 = await rig.observer("arm1")
    await rec.wait_for(is_event("fault", "arm1", code="recovering", active=True))
    status = await obs1.getStatus()
    assert status.state == "recovering"
    # the reason moves on from the cause to what is awaited once the first read-back is tried
    assert "without a clean shutdown" in status.reason or status.reason.startswith(
        "waiting for the position of"
    )
    arms = {a.arm: a for a in status.arms}
    assert not arms["arm1"].positionKnown and "recovering" in arms["arm1"].faults
    assert [(r.arm, r.cmd, r.inFlight, r.reported) for r in status.recovered] == [
        ("arm1", 7, True, False),
        ("arm2", "eight", False, False),
    ]
    assert await obs1.getState() & STATE_RECOVERING
    # arm2's application: the old run's command is reported, a new one waits
    app2 = await rig.app("arm2")
    assert app2.session is not None and app2.session.recovered == 1
    [old] = app2.recovered
    assert (old.cmd, old.code, old.rc) == ("eight", "daemon_restarted", -110)
    assert "never ran" in old.reason and old.recovered
    seen = await rec.wait_for(is_event("failed", "arm2", cmd="eight"))  # observers see it too
    assert seen.recovered
    n2 = len(fakes["arm2"].received)
    held = await app2.dwell(0.1)
    await asyncio.sleep(0.4)
    assert len(fakes["arm2"].received) == n2, "released while arm1 was not read back standing"
    assert (await obs1.getStatus()).state == "recovering"
    # arm1 comes to rest: read back, reservation rebuilt, releases resume
    fakes["arm1"].moving = False
    await app2.wait_done(held, timeout=TIMEOUT_S)
    await rec.wait_for(is_event("fault", "arm1", code="recovering", active=False))
    status = await obs1.getStatus()
    assert status.state == "running" and all(a.positionKnown for a in status.arms)
    assert not await obs1.getState() & STATE_RECOVERING
    # arm1's application, later: its in-flight command is reported with an unknown outcome
    app1 = await rig.app("arm1")
    [old1] = app1.recovered
    assert old1.cmd == 7 and "outcome is unknown" in old1.reason
    assert all(r.reported for r in (await obs1.getStatus()).recovered)
    await rig.shutdown_daemon()
    # reported once: a later start has nothing left to report, and saw the clean stop
    again = CommandJournal(journal)
    assert again.open() == [] and again.previous_clean
    again.close()


@pytest.mark.asyncio
async def test_a_clean_start_is_starting_not_recovering(
    fakes: dict[str, FakeController], rig_factory: Callable[..., Rig], tmp_path: Path
) -> None:
    rig = rig_factory(speed=1.0, daemon_kw={"journal": str(tmp_path / "j.jsonl")})
    await rig.start({arm: ("127.0.0.1", f.port) for arm, f in fakes.items()})
    obs = await rig.observer()
    # "starting" until the status tick has seen every arm standing; never "recovering"
    async with asyncio.timeout(TIMEOUT_S):
        while (state := (await obs.getStatus()).state) == "starting":
            await asyncio.sleep(0.02)
    assert state == "running"
    app = await rig.app("arm1")
    assert app.recovered == [] and app.session is not None and app.session.recovered is None
    cid = await app.dwell(0.05)
    await app.wait_done(cid, timeout=TIMEOUT_S)
    lines = [json.loads(x) for x in (tmp_path / "j.jsonl").read_text().splitlines()]
    assert [r["k"] for r in lines] == ["boot", "acc", "rel", "end"]
    assert lines[1]["wire"] == cid and lines[3]["outcome"] == "done"


def test_daemon_sigkill_mid_motion_and_restart(tmp_path: Path) -> None:
    """Real processes: sim and daemon as subprocesses, the daemon SIGKILLed mid-motion."""
    # at half speed arm1 still moves for ~7 s after the kill: the new daemon, even if slow to
    # start on a busy machine, finds it moving and must be seen recovering
    run = asyncio.run(sigkill_run(PAPER_CELL, tmp_path, speed=0.5))
    detail: dict[str, Any] = {"problems": run.problems, "notes": run.notes}
    assert run.problems == [], detail
    assert run.collisions == 0, detail
    assert not run.lost, detail
    # it died mid-motion with commands queued: at least one in flight and some queued
    assert run.notes["outcome_unknown_at_kill"] >= 3, detail
    restarted = {k: r for k, r in run.failed.items() if "daemon_restarted" in r}
    assert len(restarted) == run.notes["outcome_unknown_at_kill"], detail
    assert any("outcome is unknown" in r for r in restarted.values()), "none was in flight"
    assert any("never ran" in r for r in restarted.values())
    assert "recovering+0x10" in run.notes["states_seen"]
    assert run.recovery_s is not None and run.recovery_s < 20.0
    second = (tmp_path / "serve-2.log").read_text()
    assert "recovering:" in second and "recovery complete" in second
    assert "read back from its controller (standing)" in second


def test_daemon_sigkill_while_an_arm_is_held_and_restart(tmp_path: Path) -> None:
    """``guarded``: the daemon SIGKILLed at the guard's first hold (a motion released and paused
    at its controller).  The restarted daemon stops that motion before it reads the arm back:
    the run fails (its own check, or a timeout) if the paused motion is left to block the queue
    or to run on a later resume."""
    run = asyncio.run(sigkill_run(PAPER_CELL, tmp_path, speed=1.0, held=True))
    detail: dict[str, Any] = {"problems": run.problems, "notes": run.notes}
    assert run.problems == [], detail
    assert run.collisions == 0 and not run.lost, detail
    held = run.notes["held_arm"]
    log = (tmp_path / "sim.log").read_text()
    after_stop = log.rsplit(f"{held} stop", 1)[1]  # the restarted daemon's stop
    assert f"{held} failed" in after_stop and "stopped" in after_stop, after_stop[:500]
