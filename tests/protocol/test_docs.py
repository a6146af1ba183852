"""docs/protocol.md documents every message, event, report and result code."""

from __future__ import annotations

from pathlib import Path

from cospace.protocol import messages as m
from cospace.protocol.codes import ReturnId, code_name

DOC = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text(encoding="utf-8")


def test_every_message_documented() -> None:
    for name in [*m.REQUEST_TYPES, *m.EVENT_TYPES, *m.REPORT_TYPES]:
        assert f"`{name}`" in DOC, name


def test_every_code_documented() -> None:
    for rc in ReturnId:
        assert f"`{code_name(rc)}`" in DOC and f"{int(rc)}" in DOC, rc


def test_not_implemented_ops_are_real_ops() -> None:
    assert set(m.REQUEST_TYPES) >= m.PLANNER_NOT_IMPLEMENTED
    assert set(m.REQUEST_TYPES) >= m.MOTION_OPS


def test_example_exchanges_are_real() -> None:
    """Every ``←`` line decodes; every ``→`` line the decoder rejects is answered, in the doc,
    with exactly the reply the decoder builds."""
    from cospace.protocol.errors import ProtocolError
    from cospace.protocol.framing import (
        decode_controller_message,
        decode_request,
        decode_server_message,
    )

    lines = [ln for ln in DOC.splitlines() if ln.startswith(("→ ", "← "))]
    assert len(lines) > 50
    for i, ln in enumerate(lines):
        body = ln[2:]
        if ln.startswith("← "):
            got: object = decode_server_message(body)
            if isinstance(got, ProtocolError):
                got = decode_controller_message(body)
            assert not isinstance(got, ProtocolError), (body, got)
            continue
        req = decode_request(body)
        if isinstance(req, ProtocolError):
            answer = decode_server_message(lines[i + 1][2:])
            assert answer == req.reply(), (body, req)
