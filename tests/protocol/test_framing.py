"""LineDecoder (sans-I/O framing), encode limits, and two in-memory peers talking."""

from __future__ import annotations

import pytest

from cospace.protocol import messages as m
from cospace.protocol.codes import ReturnId
from cospace.protocol.errors import LineTooLong, LocalProtocolError, ProtocolError
from cospace.protocol.framing import LineDecoder, decode_request, decode_server_message, encode


def test_lines_across_arbitrary_chunks() -> None:
    data = b'{"a":1}\n{"b":2}\r\n\n  \n{"c":3}\n'
    for size in (1, 2, 3, 7, len(data)):
        dec = LineDecoder()
        out: list[bytes | LineTooLong] = []
        for i in range(0, len(data), size):
            out += dec.feed(data[i : i + size])
        assert out == [b'{"a":1}', b'{"b":2}', b'{"c":3}']
        assert dec.buffered == 0
        assert dec.feed_eof() == []


def test_exact_limit_is_accepted() -> None:
    dec = LineDecoder(max_line=10)
    assert dec.feed(b"x" * 10 + b"\n") == [b"x" * 10]


def test_over_long_line_reported_early_then_resumes() -> None:
    dec = LineDecoder(max_line=10)
    out = dec.feed(b"y" * 11)  # no newline yet: reported as soon as the limit is passed
    assert len(out) == 1 and isinstance(out[0], LineTooLong)
    err = out[0]
    assert err.fatal and err.rc == ReturnId.LINE_TOO_LONG and err.reply().re is None
    assert dec.buffered == 0
    assert dec.feed(b"y" * 10_000) == []  # discarded, memory stays bounded
    assert dec.buffered == 0
    assert dec.feed(b"yyy\nok\n") == [b"ok"]  # the caller may continue after the newline


def test_over_long_line_within_one_chunk() -> None:
    dec = LineDecoder(max_line=4)
    out = dec.feed(b"abc\n" + b"z" * 9 + b"\nde\n")
    assert out[0] == b"abc" and isinstance(out[1], LineTooLong) and out[2] == b"de"


def test_eof_inside_a_line() -> None:
    dec = LineDecoder()
    assert dec.feed(b'{"v":1') == []
    errs = dec.feed_eof()
    assert len(errs) == 1 and errs[0].rc == ReturnId.BAD_REQUEST
    with pytest.raises(LocalProtocolError):
        dec.feed(b"x")


def test_misuse_is_local_error() -> None:
    with pytest.raises(LocalProtocolError):
        LineDecoder(max_line=0)
    with pytest.raises(LocalProtocolError):
        encode({"v": 1})  # type: ignore[arg-type]
    with pytest.raises(LocalProtocolError):
        encode(m.TaskBegin(id=1, task="t" * 100), max_line=50)


def test_two_peers_in_memory() -> None:
    """Client and server joined by byte buffers, no sockets (h11-style test)."""
    client_out = b"".join(
        [
            encode(m.Hello(id=1, role="application", arm="arm1", credential="k")),
            b"garbage\n",
            encode(m.MovePTPJointAbs(id=2, jointPoints=(0.0,) * 6)),
        ]
    )
    server_dec = LineDecoder()
    server_out = b""
    for item in server_dec.feed(client_out):
        assert not isinstance(item, LineTooLong)
        msg = decode_request(item)
        if isinstance(msg, ProtocolError):
            server_out += encode(msg.reply())
        elif isinstance(msg, m.Hello):
            info = m.SessionInfo(server="test", role=msg.role, arm=msg.arm, maxLine=65536)
            server_out += encode(m.Reply.ok(msg.id, session=info))
        else:
            server_out += encode(m.Reply.ok(msg.id))
            server_out += encode(m.AcceptedEvent(arm="arm1", t=0.0, cmd=msg.id))
    got = [decode_server_message(x) for x in LineDecoder().feed(server_out) if isinstance(x, bytes)]
    assert [type(g).__name__ for g in got] == ["Reply", "Reply", "Reply", "AcceptedEvent"]
    hello, bad, ok, ev = got
    assert isinstance(hello, m.Reply) and hello.session is not None and hello.re == 1
    assert isinstance(bad, m.Reply) and bad.rc == ReturnId.BAD_REQUEST and bad.re is None
    assert isinstance(ok, m.Reply) and ok.rc == ReturnId.OK and ok.re == 2
    assert isinstance(ev, m.AcceptedEvent) and ev.cmd == 2
