"""The command journal (server.daemon.journal): what a restarted daemon recovers."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from cospace.server.daemon import journal as jm
from cospace.server.daemon.journal import CommandJournal, Entry, JournalError


def entry(j: CommandJournal, cmd: str, wire: int | str, op: str = "dwell") -> Entry:
    return Entry(j.boot, "arm1", cmd, wire, 1, op, 1000.0 + len(j.open_entries))


def records(path: Path) -> list[dict[str, object]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_open_commands_of_a_killed_run_are_recovered(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    j = CommandJournal(path, boot="b1")
    assert j.open() == [] and j.previous_clean
    j.accepted(entry(j, "s1:1", 1))
    j.accepted(entry(j, "s1:2", 2))
    j.accepted(entry(j, "s1:3", "three"))
    j.released("arm1", "s1:1")
    j.ended("arm1", "s1:1", "done")
    j.released("arm1", "s1:2")  # in flight when the run dies (no clean stop)
    j.close()
    k = CommandJournal(path, boot="b2")
    got = k.open()
    assert not k.previous_clean
    assert [(e.boot, e.cmd, e.wire, e.released) for e in got] == [
        ("b1", "s1:2", 2, True),
        ("b1", "s1:3", "three", False),
    ]
    # the file now holds only what is still needed, then the new run's boot
    k.close()
    kinds = [r["k"] for r in records(path)]
    assert kinds == ["acc", "rel", "acc", "boot"]


def test_told_commands_are_not_reported_again_and_a_clean_stop_is_seen(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    j = CommandJournal(path, boot="b1")
    j.open()
    j.accepted(entry(j, "s1:1", 1))
    j.accepted(entry(j, "s1:2", 2))
    j.clean_stop()  # stopped cleanly with two commands never ended (e.g. drain timed out)
    k = CommandJournal(path, boot="b2")
    got = k.open()
    assert k.previous_clean and len(got) == 2
    k.told(got[0])
    k.close()
    n = CommandJournal(path, boot="b3")
    again = n.open()
    n.close()
    assert [e.cmd for e in again] == ["s1:2"] and not n.previous_clean


def test_a_torn_last_line_is_skipped(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "j.jsonl"
    j = CommandJournal(path, boot="b1")
    j.open()
    j.accepted(entry(j, "s1:1", 1))
    j.close()
    with path.open("a") as f:
        f.write('{"k":"end","boot":"b1","arm":"arm1","cm')  # the write a crash cut short
    k = CommandJournal(path, boot="b2")
    got = k.open()
    k.close()
    assert [e.cmd for e in got] == ["s1:1"]
    assert "unreadable" in caplog.text


def test_acceptance_is_fsynced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[int] = []
    real = os.fsync
    monkeypatch.setattr(jm.os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    j = CommandJournal(tmp_path / "j.jsonl", boot="b1")
    j.open()
    before = len(synced)
    j.accepted(entry(j, "s1:1", 1))
    assert len(synced) == before + 1, "an accepted command must reach the disk before OK"
    j.released("arm1", "s1:1")
    j.ended("arm1", "s1:1", "done")
    j.close()
    assert len(synced) == before + 1  # released/ended: flushed, not fsync'd


def test_unwritable_journal_refuses(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(JournalError):
        CommandJournal(blocker / "j.jsonl").open()
    assert CommandJournal(None).open() == []  # disabled: nothing persisted, nothing recovered


def test_compaction_keeps_only_open_commands(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(jm, "COMPACT_BYTES", 2000)
    path = tmp_path / "j.jsonl"
    j = CommandJournal(path, boot="b1")
    j.open()
    j.accepted(entry(j, "keep", 0))
    for i in range(1, 60):
        j.accepted(entry(j, f"s1:{i}", i))
        j.ended("arm1", f"s1:{i}", "done")
    assert path.stat().st_size < 2000 + 400
    j.close()
    k = CommandJournal(path, boot="b2")
    got = k.open()
    k.close()
    assert [e.cmd for e in got] == ["keep"]
