"""``cospace protocol schema`` prints valid JSON with the schema of every message kind."""

from __future__ import annotations

import json

import pytest

from cospace.protocol import messages as m
from cospace.protocol.schema import SCHEMA_KEYS
from cospace.server.cli import build_parser, main


def test_protocol_schema_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert callable(build_parser().parse_args(["protocol", "schema"]).func)
    assert main(["protocol", "schema"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(SCHEMA_KEYS) <= set(doc)
    assert doc["version"] == 1
    ops = set(doc["requests"]["discriminator"]["mapping"])
    assert ops == set(m.REQUEST_TYPES)
    assert set(doc["events"]["discriminator"]["mapping"]) == set(m.EVENT_TYPES)
    assert set(doc["controller_messages"]["discriminator"]["mapping"]) == set(m.REPORT_TYPES)
    assert {"re", "rc", "code"} <= set(doc["replies"]["required"])
    # every top-level message schema requires "v"
    for name, sub in doc["requests"]["$defs"].items():
        if "op" in sub.get("properties", {}):
            assert "v" in sub["required"], name


def test_protocol_schema_compact(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["protocol", "schema", "--compact"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    json.loads(out)
