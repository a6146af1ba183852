"""encode -> decode gives back an equal message, for every message type."""

from __future__ import annotations

import json

import pytest

from cospace.protocol import messages as m
from cospace.protocol.errors import ProtocolError
from cospace.protocol.framing import (
    decode_controller_message,
    decode_event,
    decode_reply,
    decode_report,
    decode_request,
    decode_server_message,
    encode,
)
from tests.protocol import samples


def _line(msg: m.Message) -> bytes:
    raw = encode(msg)
    assert raw.endswith(b"\n") and raw.count(b"\n") == 1
    obj = json.loads(raw)
    assert next(iter(obj)) == "v" and obj["v"] == 1
    return raw[:-1]


def test_every_request_op_has_a_sample() -> None:
    assert set(samples.REQUEST_ARGS) == set(m.REQUEST_TYPES)
    assert {type(e) for e in samples.events()} == set(m.EVENT_TYPES.values())
    assert {type(r) for r in samples.reports()} == set(m.REPORT_TYPES.values())


@pytest.mark.parametrize("req", samples.requests(), ids=lambda r: r.op)
def test_request_roundtrip(req: m.RequestBase) -> None:
    line = _line(req)
    got = decode_request(line)
    assert not isinstance(got, ProtocolError), got
    assert got == req and type(got) is type(req)
    assert decode_request(line.decode()) == req  # str lines too
    assert json.loads(line)["op"] == req.op


@pytest.mark.parametrize("reply", samples.replies(), ids=lambda r: f"{r.code}-{r.re}")
def test_reply_roundtrip(reply: m.Reply) -> None:
    line = _line(reply)
    assert "re" in json.loads(line)
    assert decode_reply(line) == reply
    assert decode_server_message(line) == reply
    assert decode_controller_message(line) == reply


@pytest.mark.parametrize("event", samples.events(), ids=lambda e: e.event)
def test_event_roundtrip(event: m.EventBase) -> None:
    line = _line(event)
    assert decode_event(line) == event
    assert decode_server_message(line) == event


@pytest.mark.parametrize("report", samples.reports(), ids=lambda r: r.op)
def test_report_roundtrip(report: m.ReportBase) -> None:
    line = _line(report)
    assert decode_report(line) == report
    assert decode_controller_message(line) == report


def test_key_order_and_compact() -> None:
    raw = encode(m.MovePTPJointAbs(id=5, jointPoints=(0.0, 1.0)))
    assert raw == b'{"v":1,"id":5,"op":"movePTPJointAbs","jointPoints":[0.0,1.0]}\n'
    raw = encode(m.DoneEvent(arm="arm1", t=1.5, cmd=5))
    assert raw == b'{"v":1,"event":"done","arm":"arm1","t":1.5,"cmd":5}\n'


def test_unicode_is_utf8_not_escaped() -> None:
    req = m.TaskBegin(id="ü", task="タスク")
    raw = encode(req)
    assert "タスク".encode() in raw
    assert decode_request(raw[:-1]) == req


def test_messages_are_frozen() -> None:
    req = m.Dwell(id=1, seconds=1.0)
    with pytest.raises(ValueError):
        req.seconds = 2.0
