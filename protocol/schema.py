"""JSON Schema of every wire message, generated from the pydantic models.

``cospace protocol schema`` prints :func:`message_schemas` as one JSON document.
"""

from __future__ import annotations

from typing import Any

from pydantic import TypeAdapter

from cospace.protocol.limits import MAX_LINE, PROTOCOL_VERSION
from cospace.protocol.messages import Event, Reply, Report, Request

SCHEMA_KEYS = ("requests", "replies", "events", "controller_messages")
"""Top-level keys of :func:`message_schemas` (besides ``version`` and ``maxLine``)."""


def message_schemas() -> dict[str, Any]:
    """``{"version", "maxLine", "requests", "replies", "events", "controller_messages"}``.

    Each of the last four is a JSON Schema (draft 2020-12, as pydantic generates): requests and
    events are ``oneOf`` unions discriminated on ``op`` / ``event``; ``controller_messages`` are
    the reports a controller pushes (``reportFeedback``, ``reportDone``, ``reportFailed``,
    ``reportFault``), discriminated on ``op`` (a controller's replies follow ``replies``).
    """
    return {
        "version": PROTOCOL_VERSION,
        "maxLine": MAX_LINE,
        "requests": TypeAdapter(Request).json_schema(),
        "replies": TypeAdapter(Reply).json_schema(),
        "events": TypeAdapter(Event).json_schema(),
        "controller_messages": TypeAdapter(Report).json_schema(),
    }
