"""The audit log (``server/daemon/audit.py``) over the real rig: sessions, hellos, ownership,
commands and refusals are recorded, one JSON object per line, appended across daemon runs; and
the daemon's listen policy (loopback unless TLS and credentials are configured)."""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from cospace.robots.cell import CellConfig
from cospace.server.core.cell_model import CellModel
from cospace.server.daemon.audit import AuditLog
from cospace.server.daemon.service import ConfigurationError, PlannerDaemon

from .conftest import TIMEOUT_S, Rig, table3_X

COMMON = ("ts", "t", "kind", "session", "peer", "role", "arm")


def with_audit(config: CellConfig, path: Path) -> CellConfig:
    net = config.network.model_copy(update={"audit_log": str(path)})
    return config.model_copy(update={"network": net})


def records(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


async def wait_record(path: Path, pred: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
    """The first record satisfying ``pred``, waiting for it to be written."""
    async with asyncio.timeout(TIMEOUT_S):
        while True:
            if path.exists():
                for rec in records(path):
                    if pred(rec):
                        return rec
            await asyncio.sleep(0.01)


def kinds(recs: list[dict[str, Any]], session: int) -> list[str]:
    return [r["kind"] for r in recs if r["session"] == session]


@pytest.mark.asyncio
async def test_application_with_one_move_is_audited(
    rig_factory: Callable[..., Rig], paper_cell: CellConfig, tmp_path: Path
) -> None:
    path = tmp_path / "audit.jsonl"
    rig = await rig_factory(config=with_audit(paper_cell, path)).start()
    app = await rig.app("arm1")
    cid = await app.movePTPCartesianAbs(table3_X("arm1", "C11"))
    await app.wait_done(cid, timeout=20.0)
    await app.close()
    closed = await wait_record(path, lambda r: r["kind"] == "session_closed")
    sid = closed["session"]
    recs = records(path)
    for r in recs:
        assert all(k in r for k in COMMON), r
    assert kinds(recs, sid) == [
        "session_open",
        "ownership_taken",
        "hello_ok",
        "command",
        "ownership_released",
        "session_closed",
    ]
    by_kind = {r["kind"]: r for r in recs if r["session"] == sid}
    assert by_kind["hello_ok"]["role"] == "application" and by_kind["hello_ok"]["arm"] == "arm1"
    assert by_kind["ownership_taken"]["client"] == "integration-test"
    cmd = by_kind["command"]
    assert (cmd["op"], cmd["rc"], cmd["code"], cmd["arm"]) == (
        "movePTPCartesianAbs",
        0,
        "OK",
        "arm1",
    )
    assert cmd["id"] == cid and cmd["cmd"] == f"s{sid}:{cid}"
    ts = [r["ts"] for r in recs]
    assert ts == sorted(ts)


@pytest.mark.asyncio
async def test_refusals_are_audited_and_cross_arm_commands_impossible(
    rig_factory: Callable[..., Rig], paper_cell: CellConfig, tmp_path: Path
) -> None:
    path = tmp_path / "audit.jsonl"
    rig = await rig_factory(config=with_audit(paper_cell, path)).start()
    # a wrong credential
    peer = await rig.raw()
    reply = await peer.request("hello", role="application", arm="arm1", credential="guess")
    assert reply["code"] == "unauthorized"
    refused = await wait_record(path, lambda r: r["kind"] == "hello_refused")
    assert (refused["arm"], refused["role"], refused["code"]) == (
        "arm1",
        "application",
        "unauthorized",
    )
    assert "guess" not in path.read_text()  # credentials are never written
    # an application for arm1 cannot become arm2's too, nor name arm2 in a move
    reply = await peer.request(
        "hello", role="application", arm="arm1", credential=rig.credential("arm1")
    )
    assert reply["code"] == "OK"
    reply = await peer.request(
        "hello", role="application", arm="arm2", credential=rig.credential("arm2")
    )
    assert reply["rc"] != 0
    again = await wait_record(path, lambda r: r["kind"] == "hello_refused" and r["arm"] == "arm2")
    assert again["session"] == refused["session"]
    assert rig.d.owners.get("arm2") is None
    q2 = [float(v) for v in rig.q_start["arm2"]]
    reply = await peer.request("movePTPJointAbs", jointPoints=q2, arm="arm2")
    assert reply["rc"] != 0, reply  # there is no "arm" argument to a move
    assert not rig.d.planner.arm("arm2").queue
    # an observer's move is refused with not_owner, and recorded
    obs = await rig.raw()
    reply = await obs.request(
        "hello", role="observer", arm="arm2", credential=rig.config.network.observer_credential
    )
    assert reply["code"] == "OK"
    rid = obs.send("movePTPJointAbs", jointPoints=q2)
    reply = await obs.reply(rid)
    assert reply["code"] == "not_owner"
    rej = await wait_record(path, lambda r: r["kind"] == "rejection" and r["id"] == rid)
    assert (rej["role"], rej["arm"], rej["op"], rej["code"]) == (
        "observer",
        "arm2",
        "movePTPJointAbs",
        "not_owner",
    )
    assert not any(r["kind"] == "command" and r["arm"] == "arm2" for r in records(path))


@pytest.mark.asyncio
async def test_audit_log_is_appended_across_daemon_runs(
    rig_factory: Callable[..., Rig], paper_cell: CellConfig, tmp_path: Path
) -> None:
    path = tmp_path / "audit.jsonl"
    config = with_audit(paper_cell, path)
    first = await rig_factory(config=config).start()
    app = await first.app("arm1")
    await app.wait_done(await app.dwell(0.1), timeout=10.0)
    await first.close()
    run1 = path.read_text()
    assert '"hello_ok"' in run1 and '"command"' in run1
    second = await rig_factory(config=config).start()
    await second.app("arm2")
    await wait_record(path, lambda r: r["kind"] == "hello_ok" and r["arm"] == "arm2")
    text = path.read_text()
    assert text.startswith(run1)
    assert len(records(path)) > len(run1.splitlines())


# ------------------------------------------------------------------- units: AuditLog itself
def test_audit_log_rotates_at_its_size_limit(tmp_path: Path) -> None:
    path = tmp_path / "a.jsonl"
    audit = AuditLog(str(path), max_bytes=600)
    for i in range(20):
        audit.record("command", t=float(i), session=1, op="dwell", id=i)
    audit.close()
    assert path.stat().st_size <= 600
    old = Path(str(path) + ".1")
    assert old.exists() and old.stat().st_size <= 600
    last = [json.loads(x) for x in path.read_text().splitlines()][-1]
    assert last["id"] == 19


def test_audit_log_io_error_never_raises(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    audit = AuditLog(str(tmp_path))  # a directory: cannot be opened for appending
    with caplog.at_level(logging.WARNING, logger="cospace.audit"):
        audit.record("session_open", t=0.0)
        audit.record("session_closed", t=1.0)
    assert sum("dropped" in r.getMessage() for r in caplog.records) == 1
    AuditLog(None).record("session_open", t=0.0)  # disabled: nothing happens


# --------------------------------------------------------------- unit: the listen policy
@pytest.mark.parametrize("host", ["0.0.0.0", "192.0.2.7", "::", "example.org"])
def test_non_loopback_host_needs_tls_and_credentials(
    paper_cell: CellConfig, cell_model: CellModel, host: str
) -> None:
    with pytest.raises(ConfigurationError):
        PlannerDaemon(paper_cell, host=host, port=0, cell=cell_model)
    net = paper_cell.network
    no_creds = net.model_copy(
        update={"tls_cert": "cert.pem", "tls_key": "key.pem", "credentials": {}}
    )
    with pytest.raises(ConfigurationError):
        PlannerDaemon(
            paper_cell.model_copy(update={"network": no_creds}), host=host, cell=cell_model
        )
    tls = net.model_copy(update={"tls_cert": "cert.pem", "tls_key": "key.pem"})
    d = PlannerDaemon(paper_cell.model_copy(update={"network": tls}), host=host, cell=cell_model)
    assert d.host == host


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "127.0.0.2"])
def test_loopback_host_is_accepted_without_tls(
    paper_cell: CellConfig, cell_model: CellModel, host: str
) -> None:
    assert paper_cell.network.tls_cert is None
    d = PlannerDaemon(paper_cell, host=host, port=0, cell=cell_model)
    assert d.host == host
