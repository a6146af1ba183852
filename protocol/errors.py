"""The two kinds of protocol error, as h11 splits them.

- :class:`ProtocolError`: **the peer misbehaved** (malformed JSON, unknown op, a bad field, an
  over-long line, ...).  It carries the result code, the offending field and the reason, and
  builds the :class:`~cospace.protocol.messages.Reply` to send.  Decoders *return* it (a status,
  not an exception mid-loop); it is still an ``Exception`` so callers may raise it.  ``fatal`` says
  the session cannot continue (only :class:`LineTooLong` is fatal: the stream position is lost).
- :class:`LocalProtocolError`: **you misused me** (encoding a non-message, a message over the
  line limit, feeding a closed decoder, converting a request that is not a command).  A bug in
  the caller: raised, never sent.
"""

from __future__ import annotations

from cospace.protocol.codes import ReturnId, code_name
from cospace.protocol.messages import Reply, RequestId

_MAX_FIELD = 256
"""Characters of a field path kept in an error (a hostile key may be 64 KiB long)."""


class LocalProtocolError(Exception):
    """The caller used the protocol API wrongly (a local bug, never sent to a peer)."""


class ProtocolError(Exception):
    """The peer sent something this side cannot accept.

    ``rc`` / ``code``: the result code to reply with; ``field``: the offending field as a dotted
    path (e.g. ``carPoint.carPos``), None when the whole line is at fault; ``reason``: what is
    wrong, for people; ``re``: the request id when it could be read, else None; ``fatal``: the
    session must be closed after replying.
    """

    def __init__(
        self,
        rc: ReturnId,
        reason: str,
        field: str | None = None,
        re: RequestId | None = None,
        fatal: bool = False,
    ) -> None:
        if field is not None and len(field) > _MAX_FIELD:
            field = field[: _MAX_FIELD - 3] + "..."
        super().__init__(f"{code_name(rc)}: {field + ': ' if field else ''}{reason}")
        self.rc = rc
        self.reason = reason
        self.field = field
        self.re = re
        self.fatal = fatal

    @property
    def code(self) -> str:
        """The wire ``code`` name of :attr:`rc`."""
        return code_name(self.rc)

    def reply(self) -> Reply:
        """The error reply to send to the peer."""
        return Reply.fail(self.re, self.rc, self.reason, field=self.field)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(rc={self.rc.name}, field={self.field!r}, "
            f"reason={self.reason!r}, re={self.re!r}, fatal={self.fatal})"
        )


class LineTooLong(ProtocolError):
    """A line exceeded ``max_line`` bytes; fatal: the session should be closed after the reply."""

    def __init__(self, max_line: int, seen: int) -> None:
        super().__init__(
            ReturnId.LINE_TOO_LONG,
            f"line exceeds {max_line} bytes (at least {seen} bytes before a newline)",
            fatal=True,
        )
        self.max_line = max_line
        self.seen = seen
