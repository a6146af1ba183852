"""Every kind of bad input gives a typed ProtocolError naming the problem; nothing raises."""

from __future__ import annotations

import json

import pytest

from cospace.protocol.codes import ReturnId
from cospace.protocol.errors import LineTooLong, ProtocolError
from cospace.protocol.framing import (
    decode_controller_message,
    decode_event,
    decode_reply,
    decode_request,
    decode_server_message,
    encode,
)
from cospace.protocol.limits import MAX_DEPTH, MAX_LINE

POSE = [[1, 0, 0, 0.3], [0, -1, 0, -0.25], [0, 0, -1, 0.2]]


def req(**kw: object) -> str:
    base: dict[str, object] = {"v": 1, "id": 7}
    base.update(kw)
    return json.dumps(base)


def err(line: bytes | str) -> ProtocolError:
    got = decode_request(line)
    assert isinstance(got, ProtocolError), got
    reply = got.reply()  # always buildable and encodable
    assert encode(reply).endswith(b"\n")
    assert reply.rc == got.rc and reply.error is not None
    return got


@pytest.mark.parametrize(
    "line",
    ['{"v":1,"id":7,"op":"getState"', "not json", '{"v":1,"id":7,}', "{'v':1}", "", "  "],
)
def test_malformed_json(line: str) -> None:
    e = err(line)
    assert e.rc == ReturnId.BAD_REQUEST and e.code == "bad_request"
    assert "JSON" in e.reason


@pytest.mark.parametrize("line", ["[1,2]", '"hello"', "3", "null"])
def test_not_an_object(line: str) -> None:
    e = err(line)
    assert e.rc == ReturnId.BAD_REQUEST and "object" in e.reason


def test_unknown_op() -> None:
    e = err(req(op="movePTPWarp"))
    assert (e.rc, e.field, e.re) == (ReturnId.BAD_REQUEST, "op", 7)
    assert "movePTPWarp" in e.reason
    assert e.reply().re == 7


def test_report_sent_as_request_is_explained() -> None:
    e = err(json.dumps({"v": 1, "op": "reportDone", "cmd": 1, "t": 0}))
    assert e.field == "op" and "controller report" in e.reason


@pytest.mark.parametrize("op", [None, 5, ["getState"]])
def test_missing_or_mistyped_op(op: object) -> None:
    line = req() if op is None else req(op=op)
    e = err(line)
    assert (e.rc, e.field) == (ReturnId.BAD_REQUEST, "op")


def test_missing_field() -> None:
    e = err(req(op="movePTPJointAbs"))
    assert (e.rc, e.field, e.reason) == (ReturnId.VALUE_ERR, "jointPoints", "missing field")
    e = err(req(op="movePTPCartesianAbs", carPoint={"elbow": 0}))
    assert e.field == "carPoint.carPos" and e.reason == "missing field"


def test_missing_id() -> None:
    e = err(json.dumps({"v": 1, "op": "getState"}))
    assert (e.field, e.reason, e.re) == ("id", "missing field", None)


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"op": "movePTPJointAbs", "jointPoints": [0, "1"]}, "jointPoints[1]"),
        ({"op": "movePTPJointAbs", "jointPoints": "0,1"}, "jointPoints"),
        ({"op": "movePTPJointAbs", "jointPoints": [0, True]}, "jointPoints[1]"),
        ({"op": "movePTPJointAbs", "jointPoints": []}, "jointPoints"),
        ({"op": "setSpeedJoint", "spdRatio": 50.5}, "spdRatio"),
        ({"op": "setSpeedJoint", "spdRatio": 150}, "spdRatio"),
        ({"op": "setSpeedJoint", "spdRatio": "50"}, "spdRatio"),
        ({"op": "dwell", "seconds": -1}, "seconds"),
        ({"op": "dwell", "seconds": 1, "extra": 2}, "extra"),
        ({"op": "hello", "role": "admin", "arm": "arm1"}, "role"),
        ({"op": "hello", "role": "application"}, "arm"),
        ({"op": "hello", "role": "observer", "arm": "arm 1"}, "arm"),
        ({"op": "taskEnd", "task": ""}, "task"),
        (
            {
                "op": "setSoftLimitCartesian",
                "xLimit": {"upper": 0, "lower": 1},
                "yLimit": {"upper": 1, "lower": 0},
                "zLimit": {"upper": 1, "lower": 0},
            },
            "xLimit.lower",
        ),
        ({"op": "movePTPCartesianAbs", "carPoint": {"carPos": POSE[:2]}}, "carPoint.carPos[2]"),
        (
            {"op": "movePTPCartesianAbs", "carPoint": {"carPos": POSE, "structFlag": -1}},
            "carPoint.structFlag",
        ),
    ],
)
def test_mistyped_field(kw: dict[str, object], field: str) -> None:
    e = err(req(**kw))
    assert e.rc == ReturnId.VALUE_ERR and e.code == "VALUE_ERR"
    assert e.field == field, e
    assert e.re == 7


@pytest.mark.parametrize("rid", [True, 1.5, None, [], "", "x" * 200, 2**60, "a\nb"])
def test_bad_id(rid: object) -> None:
    e = err(json.dumps({"v": 1, "id": rid, "op": "getState"}))
    assert e.field == "id" and e.re is None


@pytest.mark.parametrize("const", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_nan_and_infinity_rejected_naming_the_field(const: str) -> None:
    e = err('{"v":1,"id":7,"op":"movePTPJointAbs","jointPoints":[0,' + const + ",0]}")
    assert (e.rc, e.field) == (ReturnId.VALUE_ERR, "jointPoints[1]")
    assert "NaN" in e.reason
    e = err('{"v":1,"id":7,"op":"dwell","seconds":' + const + "}")
    assert e.field == "seconds"
    pose = json.dumps(POSE).replace("0.3", const)
    e = err('{"v":1,"id":7,"op":"movePTPCartesianAbs","carPoint":{"carPos":' + pose + "}}")
    assert e.field == "carPoint.carPos[0][3]"


@pytest.mark.parametrize(
    "rot",
    [
        [[1, 0, 0], [0, 1, 0], [0, 0, 1.01]],  # scaled
        [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]],  # sheared
        [[1, 0, 0], [0, 1, 0], [0, 0, -1]],  # reflection
        [[0, 0, 0], [0, 0, 0], [0, 0, 0]],
    ],
)
def test_non_orthonormal_rotation(rot: list[list[float]]) -> None:
    pose = [[*rot[i], 0.1] for i in range(3)]
    e = err(req(op="movePTPCartesianAbs", carPoint={"carPos": pose}))
    assert (e.rc, e.field) == (ReturnId.VALUE_ERR, "carPoint.carPos")
    assert "rotation" in e.reason
    e = err(req(op="setBaseOffset", offset=pose))
    assert e.field == "offset"


def test_rotation_within_tolerance_accepted() -> None:
    pose = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1 + 4e-7, 0]]
    assert not isinstance(
        decode_request(req(op="movePTPCartesianAbs", carPoint={"carPos": pose})), ProtocolError
    )


def test_version() -> None:
    e = err(json.dumps({"id": 7, "op": "getState"}))
    assert (e.rc, e.field, e.re) == (ReturnId.VALUE_ERR, "v", 7)
    for v in (2, "1", 1.0, True, None):
        e = err(json.dumps({"v": v, "id": 7, "op": "getState"}))
        assert (e.rc, e.code, e.field) == (ReturnId.UNSUPPORTED_VERSION, "unsupported_version", "v")


def test_duplicate_key() -> None:
    e = err('{"v":1,"id":7,"op":"getState","op":"stop"}')
    assert (e.rc, e.field) == (ReturnId.BAD_REQUEST, "op")
    assert "duplicate" in e.reason


def test_deep_nesting_bounded() -> None:
    for n in (10_000, 100_000):  # 100 000 only fits with a larger line limit
        for line in ("[" * n + "]" * n, '{"v":1,"id":7,"op":"getState","x":' + "[" * n):
            e = decode_request(line, max_line=1_000_000)
            assert isinstance(e, ProtocolError)
            assert e.rc == ReturnId.BAD_REQUEST and "nested" in e.reason
    assert "nested" in err("[" * 10_000).reason
    ok_depth = (
        '{"v":1,"id":7,"op":"getState","x":' + "[" * (MAX_DEPTH - 1) + "]" * (MAX_DEPTH - 1) + "}"
    )
    assert err(ok_depth).field == "x"  # parsed; then rejected as an unknown field
    # brackets inside strings do not count
    assert not isinstance(decode_request(req(op="taskBegin", task="[" * 100)), ProtocolError)


def test_huge_integer() -> None:
    # valid JSON, a value out of range: VALUE_ERR naming the field (was bad_request, with
    # Python's own sys.set_int_max_str_digits advice as the reason; issue 13)
    e = err('{"v":1,"id":' + "9" * 5000 + ',"op":"getState"}')
    assert (e.rc, e.field) == (ReturnId.VALUE_ERR, "id")
    assert "5000-digit integer" in e.reason and "set_int_max_str_digits" not in e.reason


@pytest.mark.parametrize(
    "raw", [b"\xff\xfe{}", b'{"v":1,"id":"\xc3\x28","op":"getState"}', b"\xed\xa0\x80"]
)
def test_non_utf8(raw: bytes) -> None:
    e = err(raw)
    assert e.rc == ReturnId.BAD_REQUEST and "UTF-8" in e.reason


def test_over_long_line_given_to_decoder() -> None:
    e = err(b"{" + b" " * MAX_LINE + b"}")
    assert isinstance(e, LineTooLong) and e.fatal and e.rc == ReturnId.LINE_TOO_LONG
    assert e.code == "line_too_long"


def test_other_decoders() -> None:
    e0 = decode_event('{"v":1,"event":"boom","arm":"a","t":0}')
    assert isinstance(e0, ProtocolError) and e0.field == "event"
    e: object = decode_event('{"v":1,"event":"done","arm":"a","t":-1,"cmd":1}')
    assert isinstance(e, ProtocolError) and e.field == "t"
    e = decode_reply('{"v":1,"re":1,"rc":0,"code":"NG"}')
    assert isinstance(e, ProtocolError) and e.field == "code"
    e = decode_reply('{"v":1,"re":1,"rc":-42,"code":"NG"}')
    assert isinstance(e, ProtocolError) and e.field == "rc"
    e = decode_controller_message('{"v":1,"op":"movePTPJointAbs","id":1,"jointPoints":[0]}')
    assert isinstance(e, ProtocolError) and e.field == "op" and "request" in e.reason
    e = decode_controller_message('{"v":1,"op":"reportFeedback","seq":-1,"t":0,"pos":[0]}')
    assert isinstance(e, ProtocolError) and e.field == "seq"
    e = decode_server_message('{"v":1}')
    assert isinstance(e, ProtocolError) and e.rc == ReturnId.BAD_REQUEST


def test_session_stays_usable_after_errors() -> None:
    """A sequence of bad lines then a good one: each bad line is answered, the good one works."""
    lines = [
        "nope",
        req(op="warp"),
        req(op="dwell"),
        req(op="dwell", seconds=float("nan")),
        req(op="dwell", seconds=1),
    ]
    results = [decode_request(x) for x in lines]
    assert all(isinstance(r, ProtocolError) for r in results[:-1])
    assert not isinstance(results[-1], ProtocolError)


def test_oversized_containers_rejected_cheaply() -> None:
    e = err(req(op="movePTPJointAbs", jointPoints=["a"] * 5000))
    assert (e.rc, e.field, e.re) == (ReturnId.VALUE_ERR, "jointPoints", 7)
    e = err(req(op="movePTPJointAbs", jointPoints=[0.0] * 40))  # within MAX_ITEMS, > MAX_JOINTS
    assert e.field == "jointPoints"


def test_huge_key_names_still_give_a_valid_reply() -> None:
    name = "k" * 20_000
    e = err(req(op="getState", **{name: 1}))
    assert e.reason == "unknown field" and e.field is not None and len(e.field) <= 256
    e = err(f'{{"v":1,"id":7,"op":"getState","{name}":1,"{name}":2}}')
    assert "duplicate" in e.reason
    reply = e.reply()
    assert reply.error is not None and reply.error.field is not None
    assert len(encode(reply)) < 2000


# --- error texts that help (issue 13): the field and the reason, never Python's internals


@pytest.mark.parametrize(
    ("line", "field"),
    [
        ('{"v":1,"id":7,"op":"dwell","seconds":' + "9" * 5000 + "}", "seconds"),
        ('{"v":1,"id":7,"op":"dwell","seconds":' + "9" * 400 + "}", "seconds"),
        ('{"v":1,"id":7,"op":"movePTPJointAbs","jointPoints":[0,-' + "1" * 30 + "]}", None),
        ('{"v":' + "1" * 2000 + ',"id":7,"op":"getState"}', "v"),
    ],
)
def test_a_long_integer_names_its_field_and_the_digit_limit(line: str, field: str | None) -> None:
    e = err(line)
    assert e.rc == ReturnId.VALUE_ERR
    assert e.field == (field or "jointPoints[1]")
    assert e.re == 7
    assert "-digit integer: integers are limited to 20 digits" in e.reason
    assert "sys." not in e.reason and len(e.reason) < 200


def test_twenty_digit_integers_are_still_numbers() -> None:
    e = err(req(op="dwell", seconds=10**19))
    assert (e.field, e.rc) == ("seconds", ReturnId.VALUE_ERR)
    assert "less than or equal to 3600" in e.reason


@pytest.mark.parametrize(
    ("v", "what"),
    [
        (True, "a boolean"),
        ("1", "a string"),
        (1.0, "a number with a decimal point or an exponent"),
        (None, "null"),
    ],
)
def test_a_version_of_the_wrong_type_says_so(v: object, what: str) -> None:
    e = err(json.dumps({"v": v, "id": 7, "op": "getState"}))
    assert (e.rc, e.field, e.re) == (ReturnId.UNSUPPORTED_VERSION, "v", 7)
    assert f"the protocol version is an integer, not {what}; this peer speaks 1" == e.reason
    assert "True" not in e.reason


def test_an_unknown_version_names_it() -> None:
    e = err(json.dumps({"v": 2, "id": 7, "op": "getState"}))
    assert e.reason == "protocol version 2 is not spoken here; this peer speaks 1"


@pytest.mark.parametrize(
    ("rid", "what"),
    [
        ("", "an empty string"),
        ("x" * 200, "a string of 200 characters"),
        ("a\u0001", "a string with a non-printable character"),
        (True, "a boolean"),
        (1.5, "a number with a decimal point or an exponent"),
        (2**60, "an integer beyond ±(2^53 − 1)"),
        (None, "null"),
        ([1], "an array"),
    ],
)
def test_an_unusable_id_says_why_and_that_the_reply_cannot_name_it(rid: object, what: str) -> None:
    e = err(json.dumps({"v": 1, "id": rid, "op": "getState"}))
    assert (e.rc, e.field, e.re) == (ReturnId.VALUE_ERR, "id", None)
    assert f"not {what};" in e.reason
    assert "re: null" in e.reason
    assert "more error" not in e.reason


def test_a_union_field_reports_one_error_for_its_own_type() -> None:
    e = err(req(op="hello", role="application", arm="arm1", credential="x" * 2000))
    assert e.field == "credential"
    assert "more" not in e.reason
    e = err(req(op="movePTPJointAbs", jointPoints=[0, "x", 0, 0, 0, "y"]))
    assert e.field == "jointPoints[1]"
    assert e.reason.endswith("(and 1 more field in error)")
