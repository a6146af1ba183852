"""Random bytes and lines never make the framing or the decoders raise."""

from __future__ import annotations

import json

from hypothesis import given, settings
from hypothesis import strategies as st

from cospace.protocol import messages as m
from cospace.protocol.errors import LineTooLong, ProtocolError
from cospace.protocol.framing import (
    LineDecoder,
    decode_controller_message,
    decode_event,
    decode_reply,
    decode_request,
    decode_server_message,
)

DECODERS = (
    decode_request,
    decode_reply,
    decode_event,
    decode_controller_message,
    decode_server_message,
)
OK_TYPES = (m.Message, ProtocolError)

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=12), kids, max_size=4)
    ),
    max_leaves=20,
)
keys = st.sampled_from(
    [
        "v",
        "id",
        "op",
        "re",
        "rc",
        "code",
        "event",
        "arm",
        "t",
        "cmd",
        "carPoint",
        "jointPoints",
        "pos",
        "seq",
        "seconds",
        "role",
        "task",
        "error",
        "state",
    ]
)
ops = st.sampled_from([*m.REQUEST_TYPES, *m.REPORT_TYPES, *m.EVENT_TYPES, "x"])
near_messages = st.fixed_dictionaries(
    {"v": st.sampled_from([1, 1, 1, 2, "1"])},
    optional={"id": json_values, "op": ops, "event": ops, "re": json_values},
).flatmap(
    lambda base: st.dictionaries(keys, json_values, max_size=5).map(lambda extra: {**extra, **base})
)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.integers(min_value=1, max_value=64))
def test_decoder_and_decoders_on_random_bytes(data: bytes, max_line: int) -> None:
    dec = LineDecoder(max_line=max_line)
    for item in dec.feed(data) + list(dec.feed_eof()):
        if isinstance(item, ProtocolError):
            assert isinstance(item, LineTooLong) or item.rc < 0
            continue
        assert len(item) <= max_line and b"\n" not in item
        for decode in DECODERS:
            assert isinstance(decode(item), OK_TYPES)


@settings(max_examples=300, deadline=None)
@given(near_messages)
def test_decoders_on_near_miss_messages(obj: dict[str, object]) -> None:
    line = json.dumps(obj)
    for decode in DECODERS:
        got = decode(line)
        assert isinstance(got, OK_TYPES)
        if isinstance(got, ProtocolError):
            got.reply()  # the error reply can always be built


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_decoders_on_random_text(text: str) -> None:
    for decode in DECODERS:
        assert isinstance(decode(text), OK_TYPES)
