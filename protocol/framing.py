"""JSON Lines framing and message decoding, sans I/O (as h11 and wsproto: bytes in, events out).

Reading::

    decoder = LineDecoder()                   # one per connection
    for item in decoder.feed(data):           # bytes from the socket, any chunking
        if isinstance(item, ProtocolError):   # LineTooLong: reply, then close the session
            send(encode(item.reply())); close(); break
        msg = decode_request(item)            # or decode_controller_message / decode_event ...
        if isinstance(msg, ProtocolError):    # the peer misbehaved: reply, keep the session
            send(encode(msg.reply())); continue
        handle(msg)

Writing: ``encode(msg)`` gives one line of UTF-8 JSON terminated by ``"\\n"``.

Every decoder takes one line (bytes or str, without its newline) and returns either a validated,
frozen message or a :class:`~cospace.protocol.errors.ProtocolError` naming the offending field.
Nothing a peer sends makes them raise.
"""

from __future__ import annotations

import functools
import json
import math
import re
from collections.abc import Callable
from typing import Any, TypeVar

from pydantic import TypeAdapter, ValidationError

from cospace.protocol.codes import ReturnId
from cospace.protocol.errors import LineTooLong, LocalProtocolError, ProtocolError
from cospace.protocol.limits import (
    MAX_DEPTH,
    MAX_ID,
    MAX_INT_DIGITS,
    MAX_ITEMS,
    MAX_LINE,
    MAX_SAFE_INT,
    SUPPORTED_VERSIONS,
)
from cospace.protocol.messages import (
    EVENT_TYPES,
    REPORT_TYPES,
    REQUEST_TYPES,
    ControllerMessage,
    Event,
    FieldValueError,
    Message,
    Reply,
    Report,
    Request,
    RequestId,
    ServerMessage,
    WireModel,
)

T = TypeVar("T")

# ---------------------------------------------------------------------------------------------
# Framing


class LineDecoder:
    """Splits a byte stream into lines of at most ``max_line`` bytes (newline excluded).

    :meth:`feed` returns, in order, each complete line (``bytes``, without ``"\\n"`` and a
    trailing ``"\\r"``; blank lines are skipped) and a :class:`LineTooLong` for each line that
    went over the limit.  An over-long line is reported as soon as the limit is passed, its
    remaining bytes are discarded up to the next newline, and decoding resumes after it — so a
    caller *may* continue, but the daemon's policy is to reply and close the session.
    Memory held is bounded by ``max_line``.
    """

    def __init__(self, max_line: int = MAX_LINE) -> None:
        if max_line < 1:
            raise LocalProtocolError(f"max_line must be >= 1, got {max_line}")
        self.max_line = max_line
        self._buf = bytearray()
        self._discarding = False
        self._seen = 0  # bytes of the current over-long line so far
        self._closed = False

    @property
    def buffered(self) -> int:
        """Bytes of an incomplete line held, waiting for its newline."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes | LineTooLong]:
        """Take ``data`` (any chunk of the stream); return the lines and errors it completes."""
        if self._closed:
            raise LocalProtocolError("feed() after feed_eof()")
        chunk = bytes(data)
        out: list[bytes | LineTooLong] = []
        start = 0
        while True:
            nl = chunk.find(b"\n", start)
            piece = chunk[start:] if nl < 0 else chunk[start:nl]
            if self._discarding:
                self._seen += len(piece)
                if nl >= 0:
                    self._discarding = False
            elif len(self._buf) + len(piece) > self.max_line:
                out.append(LineTooLong(self.max_line, len(self._buf) + len(piece)))
                self._buf.clear()
                self._discarding = nl < 0
            elif nl >= 0:
                self._buf += piece
                line = bytes(self._buf)
                self._buf.clear()
                if line.endswith(b"\r"):
                    line = line[:-1]
                if line.strip():
                    out.append(line)
            else:
                self._buf += piece
            if nl < 0:
                return out
            start = nl + 1

    def feed_eof(self) -> list[ProtocolError]:
        """The stream ended: an incomplete last line is an error (the decoder is then closed)."""
        self._closed = True
        if self._buf.strip():
            n = len(self._buf)
            self._buf.clear()
            return [ProtocolError(ReturnId.BAD_REQUEST, f"stream ended inside a line ({n} bytes)")]
        self._buf.clear()
        return []


def encode(msg: Message, max_line: int = MAX_LINE) -> bytes:
    """One message as a line: compact UTF-8 JSON and ``"\\n"``.

    Keys come in a fixed order (``v``; then ``re``, ``rc``, ``code``, ``error`` for a reply, or
    ``id``, ``op`` / ``event``, ``arm``, ``t`` for the others; then the rest in model order);
    None-valued optional fields are left out, except a reply's ``re``.
    Raises :class:`LocalProtocolError` for a non-message or a line over ``max_line`` bytes.
    """
    if not isinstance(msg, Message):
        raise LocalProtocolError(f"encode() takes a protocol message, not {type(msg).__name__}")
    data = msg.model_dump(mode="json", exclude_none=True)
    if isinstance(msg, Reply):
        data.setdefault("re", None)
    first = _REPLY_KEYS if isinstance(msg, Reply) else _KEY_ORDER
    ordered = {k: data.pop(k) for k in first if k in data}
    ordered.update(data)
    line = json.dumps(ordered, ensure_ascii=False, separators=(",", ":"), allow_nan=False)
    raw = line.encode("utf-8")
    if len(raw) > max_line:
        raise LocalProtocolError(f"encoded {type(msg).__name__} is {len(raw)} bytes > {max_line}")
    return raw + b"\n"


_REPLY_KEYS = ("v", "re", "rc", "code", "error")
_KEY_ORDER = ("v", "id", "op", "event", "arm", "t")


# ---------------------------------------------------------------------------------------------
# Parsing a line into a JSON object


class _DuplicateKey(ValueError):
    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def _pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj: dict[str, Any] = {}
    for k, v in pairs:
        if k in obj:
            raise _DuplicateKey(k)
        obj[k] = v
    return obj


def _constant(name: str) -> float:
    # NaN / Infinity / -Infinity are not JSON; keep them as floats so that validation rejects
    # them naming the field they were in ("finite number").
    return float(name.lower().replace("infinity", "inf"))


_TOKEN = re.compile(r'\\.|["\[\]{}]', re.DOTALL)


def _depth(text: str) -> int:
    """Maximum nesting of arrays/objects in ``text``, brackets inside strings not counted.

    Linear in ``len(text)`` (one regex scan over quotes, escapes and brackets; no backtracking),
    so a hostile line cannot make it slow.
    """
    if text.count("[") + text.count("{") <= MAX_DEPTH:
        return 0  # cannot be deeper than the number of openers
    depth = best = 0
    in_string = False
    for tok in _TOKEN.finditer(text):
        ch = tok.group()
        if ch == '"':
            in_string = not in_string
        elif in_string or len(ch) > 1:
            continue  # a bracket inside a string, or an escape
        elif ch in "[{":
            depth += 1
            best = max(best, depth)
        else:
            depth -= 1
    return best


class _LongInteger:
    """An integer literal of more than ``MAX_INT_DIGITS`` digits, kept unconverted (Python
    refuses to build integers over 4300 digits, and a long one costs quadratic time)."""

    __slots__ = ("digits",)

    def __init__(self, digits: int) -> None:
        self.digits = digits


def _integer(text: str) -> int | _LongInteger:
    digits = len(text) - (text[0] == "-")
    if digits > MAX_INT_DIGITS:
        return _LongInteger(digits)
    return int(text)


def _first_bad_entry(x: object, path: str = "") -> tuple[str, str] | None:
    """``(path, reason)`` of the first array or object with more than ``MAX_ITEMS`` entries, or
    the first integer literal longer than ``MAX_INT_DIGITS`` digits; None when there is none."""
    if isinstance(x, _LongInteger):
        return path, (
            f"a {x.digits}-digit integer: integers are limited to {MAX_INT_DIGITS} digits "
            "(ids and sequence numbers to ±(2^53 − 1))"
        )
    if isinstance(x, list):
        if len(x) > MAX_ITEMS:
            return path, f"more than {MAX_ITEMS} entries"
        for i, item in enumerate(x):
            found = _first_bad_entry(item, f"{path}[{i}]")
            if found is not None:
                return found
    elif isinstance(x, dict):
        if len(x) > MAX_ITEMS:
            return path, f"more than {MAX_ITEMS} entries"
        for k, item in x.items():
            found = _first_bad_entry(item, f"{path}.{k}" if path else str(k))
            if found is not None:
                return found
    return None


def parse_line(line: bytes | str, max_line: int = MAX_LINE) -> dict[str, Any] | ProtocolError:
    """One line -> its JSON object, or the :class:`ProtocolError` saying why it is not one.

    Checks, in order: size (``line_too_long``, fatal), UTF-8, nesting depth (``MAX_DEPTH``),
    JSON syntax, duplicate keys, that the top level is an object, and that no array or object
    has more than ``MAX_ITEMS`` entries (so validation stays cheap) and no integer literal more
    than ``MAX_INT_DIGITS`` digits (``VALUE_ERR`` naming the field).  NaN and infinities are
    let through as floats for the model validation to reject with the field's name.
    """
    size = len(line) if isinstance(line, bytes) else len(line.encode("utf-8", "surrogatepass"))
    if size > max_line:
        return LineTooLong(max_line, size)
    if isinstance(line, bytes):
        try:
            text = line.decode("utf-8")
        except UnicodeDecodeError as err:
            return ProtocolError(
                ReturnId.BAD_REQUEST, f"not valid UTF-8 at byte {err.start}: {err.reason}"
            )
    else:
        text = line
    depth = _depth(text)
    if depth > MAX_DEPTH:
        return ProtocolError(
            ReturnId.BAD_REQUEST, f"JSON nested {depth} levels deep; the limit is {MAX_DEPTH}"
        )
    try:
        obj = json.loads(
            text, parse_constant=_constant, parse_int=_integer, object_pairs_hook=_pairs
        )
    except _DuplicateKey as err:
        return ProtocolError(ReturnId.BAD_REQUEST, "duplicate key", field=err.key)
    except json.JSONDecodeError as err:
        return ProtocolError(
            ReturnId.BAD_REQUEST, f"malformed JSON: {err.msg} at column {err.colno}"
        )
    except (ValueError, RecursionError) as err:  # not expected: long integers are kept aside
        return ProtocolError(ReturnId.BAD_REQUEST, f"malformed JSON: {err}")
    if not isinstance(obj, dict):
        return ProtocolError(
            ReturnId.BAD_REQUEST, f"a message is a JSON object, not {_json_type(obj)}"
        )
    bad = _first_bad_entry(obj)
    if bad is not None:
        where, why = bad
        return ProtocolError(
            ReturnId.VALUE_ERR, why, field=where or None, re=_request_id(obj, "id")
        )
    return obj


# ---------------------------------------------------------------------------------------------
# Validation errors -> ProtocolError


def _json_type(x: object) -> str:
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "a boolean"
    if isinstance(x, int | float):
        return "a number"
    if isinstance(x, str):
        return "a string"
    if isinstance(x, list):
        return "an array"
    if isinstance(x, dict):
        return "an object"
    return type(x).__name__


_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@functools.cache
def _model_names() -> frozenset[str]:
    names: set[str] = set()
    todo: list[type[WireModel]] = [WireModel]
    while todo:
        cls = todo.pop()
        names.add(cls.__name__)
        todo.extend(cls.__subclasses__())
    return frozenset(names)


def _path(loc: tuple[int | str, ...], skip_first: bool) -> str:
    """A pydantic ``loc`` as a dotted path: ``carPoint.carPos[1][2]``."""
    parts = loc[1:] if skip_first else loc
    model_names = _model_names()
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        elif _IDENT.match(p) and p not in model_names:
            out += f".{p}" if out else p
        # else: a union member's type label (e.g. "tuple[float, ...]"): not a field
    return out


def _from_validation(err: ValidationError, re_: RequestId | None, tagged: bool) -> ProtocolError:
    errors = err.errors(include_url=False)
    paths = [_path(tuple(e["loc"]), skip_first=tagged) for e in errors]
    field = paths[0]
    # A union (e.g. a number or a string) reports one error per member at the same field: they
    # are one error; the member of the value's own type says what is wrong with it (a string
    # too long rather than "not an integer").
    same = [e for e, p in zip(errors, paths, strict=True) if p == field]
    first = next((e for e in same if not e["type"].endswith("_type")), same[0])
    more = len(set(paths)) - 1
    ctx = first.get("ctx") or {}
    cause = ctx.get("error")
    if isinstance(cause, FieldValueError):
        field = f"{field}.{cause.field}" if field else cause.field
        reason = str(cause)
    elif first["type"] == "missing":
        reason = "missing field"
    elif first["type"] == "extra_forbidden":
        reason = "unknown field"
    elif first["type"] == "finite_number":
        reason = "NaN and infinite numbers are not allowed"
    else:
        msg = str(first["msg"]).removeprefix("Value error, ")
        reason = msg
        if first["type"].endswith("_type") or first["type"] in ("literal_error", "enum"):
            reason = f"{msg} (got {_json_type(first.get('input'))})"
    if more:
        reason += f" (and {more} more field{'s' if more > 1 else ''} in error)"
    return ProtocolError(ReturnId.VALUE_ERR, reason, field=field or None, re=re_)


# ---------------------------------------------------------------------------------------------
# Decoders


def _request_id(obj: dict[str, Any], key: str) -> RequestId | None:
    """The id in ``obj[key]`` if it is a usable one (for error replies), else None."""
    return usable_request_id(obj.get(key))


def usable_request_id(x: object) -> RequestId | None:
    """``x`` if it is a request id a reply may carry (an int within ±(2^53 - 1), or 1 to
    ``MAX_ID`` printable characters), else None."""
    if isinstance(x, bool):
        return None
    if isinstance(x, int) and -MAX_SAFE_INT <= x <= MAX_SAFE_INT:
        return x
    if isinstance(x, str) and 0 < len(x) <= MAX_ID and x.isprintable():
        return x
    return None


def _check_version(obj: dict[str, Any], re_: RequestId | None) -> ProtocolError | None:
    if "v" not in obj:
        return ProtocolError(ReturnId.VALUE_ERR, "missing protocol version", field="v", re=re_)
    v = obj["v"]
    speaks = ", ".join(str(n) for n in sorted(SUPPORTED_VERSIONS))
    if isinstance(v, bool) or not isinstance(v, int):
        what = _NON_INTEGER if isinstance(v, float) else _json_type(v)
        return ProtocolError(
            ReturnId.UNSUPPORTED_VERSION,
            f"the protocol version is an integer, not {what}; this peer speaks {speaks}",
            field="v",
            re=re_,
        )
    if v not in SUPPORTED_VERSIONS:
        return ProtocolError(
            ReturnId.UNSUPPORTED_VERSION,
            f"protocol version {v} is not spoken here; this peer speaks {speaks}",
            field="v",
            re=re_,
        )
    return None


_NON_INTEGER = "a number with a decimal point or an exponent"


def _id_problem(x: object) -> str | None:
    """Why ``x`` cannot be a request id (None when it can)."""
    if isinstance(x, bool) or not isinstance(x, int | str):
        if isinstance(x, float):
            return _NON_INTEGER if math.isfinite(x) else "an infinite number"
        return _json_type(x)
    if isinstance(x, int):
        return None if -MAX_SAFE_INT <= x <= MAX_SAFE_INT else "an integer beyond ±(2^53 − 1)"
    if not x:
        return "an empty string"
    if len(x) > MAX_ID:
        return f"a string of {len(x)} characters"
    if not x.isprintable():
        return "a string with a non-printable character"
    return None


def _check_id(obj: dict[str, Any]) -> ProtocolError | None:
    """A request's ``id`` that is there but unusable: the reply cannot echo it (``re: null``)."""
    if "id" not in obj:
        return None  # validation says "missing field"
    problem = _id_problem(obj["id"])
    if problem is None:
        return None
    return ProtocolError(
        ReturnId.VALUE_ERR,
        f"a request id is an integer within ±(2^53 − 1) or a printable string of 1 to {MAX_ID} "
        f"characters, not {problem}; this reply cannot name the request (re: null)",
        field="id",
    )


def _check_tag(
    obj: dict[str, Any], key: str, known: dict[str, Any], what: str, re_: RequestId | None
) -> ProtocolError | None:
    if key not in obj:
        return ProtocolError(ReturnId.BAD_REQUEST, f"missing {what} name", field=key, re=re_)
    tag = obj[key]
    if not isinstance(tag, str):
        return ProtocolError(
            ReturnId.BAD_REQUEST,
            f"{what} name must be a string (got {_json_type(tag)})",
            field=key,
            re=re_,
        )
    if tag not in known:
        shown = tag if len(tag) <= 64 else tag[:61] + "..."
        hint = ""
        if key == "op" and tag in REPORT_TYPES and known is REQUEST_TYPES:
            hint = " (a controller report, not a request)"
        elif key == "op" and tag in REQUEST_TYPES and known is REPORT_TYPES:
            hint = " (a request, not a controller report)"
        return ProtocolError(
            ReturnId.BAD_REQUEST, f"unknown {what} {shown!r}{hint}", field=key, re=re_
        )
    return None


_REQUEST: TypeAdapter[Request] = TypeAdapter(Request)
_REPLY: TypeAdapter[Reply] = TypeAdapter(Reply)
_EVENT: TypeAdapter[Event] = TypeAdapter(Event)
_REPORT: TypeAdapter[Report] = TypeAdapter(Report)


def _decoder(
    line: bytes | str,
    max_line: int,
    id_key: str,
    route: Callable[[dict[str, Any], RequestId | None], T | ProtocolError],
) -> T | ProtocolError:
    obj = parse_line(line, max_line)
    if isinstance(obj, ProtocolError):
        return obj
    re_ = _request_id(obj, id_key)
    bad = _check_version(obj, re_)
    if bad is not None:
        return bad
    return route(obj, re_)


def _route_request(obj: dict[str, Any], re_: RequestId | None) -> Request | ProtocolError:
    bad = _check_tag(obj, "op", REQUEST_TYPES, "op", re_) or _check_id(obj)
    if bad is not None:
        return bad
    try:
        return _REQUEST.validate_python(obj)
    except ValidationError as err:
        return _from_validation(err, re_, tagged=True)


def _route_reply(obj: dict[str, Any], re_: RequestId | None) -> Reply | ProtocolError:
    try:
        return _REPLY.validate_python(obj)
    except ValidationError as err:
        return _from_validation(err, re_, tagged=False)


def _route_event(obj: dict[str, Any], re_: RequestId | None) -> Event | ProtocolError:
    bad = _check_tag(obj, "event", EVENT_TYPES, "event", None)
    if bad is not None:
        return bad
    try:
        return _EVENT.validate_python(obj)
    except ValidationError as err:
        return _from_validation(err, None, tagged=True)


def _route_report(obj: dict[str, Any], re_: RequestId | None) -> Report | ProtocolError:
    bad = _check_tag(obj, "op", REPORT_TYPES, "report", None)
    if bad is not None:
        return bad
    try:
        return _REPORT.validate_python(obj)
    except ValidationError as err:
        return _from_validation(err, None, tagged=True)


def decode_request(line: bytes | str, max_line: int = MAX_LINE) -> Request | ProtocolError:
    """A request line (application -> planner, planner -> controller) -> :data:`Request`.

    The returned error carries the request's id (``re``) when it could be read, so its
    :meth:`~ProtocolError.reply` answers the right request.
    """
    return _decoder(line, max_line, "id", _route_request)


def decode_reply(line: bytes | str, max_line: int = MAX_LINE) -> Reply | ProtocolError:
    """A reply line -> :class:`Reply`."""
    return _decoder(line, max_line, "re", _route_reply)


def decode_event(line: bytes | str, max_line: int = MAX_LINE) -> Event | ProtocolError:
    """An event line (planner -> application / observer) -> :data:`Event`."""
    return _decoder(line, max_line, "", _route_event)


def decode_report(line: bytes | str, max_line: int = MAX_LINE) -> Report | ProtocolError:
    """A controller report line -> :data:`Report`."""
    return _decoder(line, max_line, "", _route_report)


def _route_controller(
    obj: dict[str, Any], re_: RequestId | None
) -> ControllerMessage | ProtocolError:
    if "re" in obj:
        return _route_reply(obj, _request_id(obj, "re"))
    return _route_report(obj, None)


def _route_server(obj: dict[str, Any], re_: RequestId | None) -> ServerMessage | ProtocolError:
    if "re" in obj:
        return _route_reply(obj, _request_id(obj, "re"))
    if "event" in obj:
        return _route_event(obj, None)
    return ProtocolError(ReturnId.BAD_REQUEST, 'neither a reply ("re") nor an event ("event")')


def decode_controller_message(
    line: bytes | str, max_line: int = MAX_LINE
) -> ControllerMessage | ProtocolError:
    """What a controller sends (controller -> planner): a :class:`Reply` (has ``re``) to one of
    the planner's requests, or a :data:`Report` (``reportFeedback`` / ``reportDone`` /
    ``reportFailed`` / ``reportFault``)."""
    return _decoder(line, max_line, "", _route_controller)


def decode_server_message(
    line: bytes | str, max_line: int = MAX_LINE
) -> ServerMessage | ProtocolError:
    """What an application or observer receives: a :class:`Reply` (has ``re``) or an
    :data:`Event` (has ``event``)."""
    return _decoder(line, max_line, "", _route_server)
