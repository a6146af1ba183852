"""The middle-level interface (MLI) on the wire, and the command types the planner uses.

- :mod:`cospace.protocol.messages`: pydantic models of every message (requests, replies, events,
  controller reports), discriminated on ``op`` / ``event``.
- :mod:`cospace.protocol.framing`: JSON Lines framing
  (:class:`~cospace.protocol.framing.LineDecoder`), ``encode`` and the ``decode_*`` functions,
  sans I/O.
- :mod:`cospace.protocol.errors`: ``ProtocolError`` (the peer misbehaved) and
  ``LocalProtocolError`` (local misuse).
- :mod:`cospace.protocol.codes`: result codes (MCI ``RETURN_ID`` and cospace extensions).
- :mod:`cospace.protocol.limits`: the protocol version and named limits.
- :mod:`cospace.protocol.convert`: wire <-> planner types; :mod:`cospace.protocol.commands`:
  the planner's command types; :mod:`cospace.protocol.schema`: the JSON Schema document.

See ``docs/protocol.md``.
"""
