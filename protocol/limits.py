"""Named limits of the wire protocol, each with where its number comes from.

A peer that exceeds one gets a typed error reply (see :mod:`cospace.protocol.framing`); these are
not tuning knobs but the contract, so both sides may rely on them.
"""

from __future__ import annotations

from typing import Final

PROTOCOL_VERSION: Final = 1
"""The protocol version every message carries as ``"v"``."""

SUPPORTED_VERSIONS: frozenset[int] = frozenset({PROTOCOL_VERSION})
"""Versions this implementation decodes; anything else is ``unsupported_version``."""

MAX_LINE = 65536
"""Bytes per line, newline excluded (64 KiB).  The largest legitimate message is a reply with a
few dozen alarms or soft limits, well under 4 KiB; 64 KiB leaves room while bounding a
session's buffer.  An over-long line is ``line_too_long`` and closes the session."""

MAX_DEPTH = 32
"""Nesting depth of JSON arrays and objects.  The deepest message (a reply carrying a
``CarPosWithElbow``) nests 4 levels; 32 keeps the JSON parser far from Python's recursion
limit (10 000 nested arrays would otherwise raise ``RecursionError``)."""

MAX_JOINTS = 32
"""Entries of a ``JointPos`` (rad) or per-joint sequence.  Industrial arms have 6 or 7 axes;
32 covers dual-arm and rail-mounted units."""

MAX_ID = 128
"""Characters of a string request id."""

MAX_NAME = 64
"""Characters of an arm name (cell file names, ``[A-Za-z0-9_.:-]``)."""

MAX_LABEL = 128
"""Characters of a task name or label."""

MAX_TEXT = 1024
"""Characters of free text: reasons, credentials, client descriptions."""

MAX_ITEMS = 256
"""Entries of any JSON array or object in a message (checked before validation, so a line of
thousands of bad entries costs one cheap walk, not thousands of validation errors); also the
bound of alarm, blocking-arm and arm lists."""

MAX_DWELL_S = 3600.0
"""Longest ``dwell`` (s); longer waits are an application's own business."""

MAX_SAFE_INT = 2**53 - 1
"""Largest integer a JSON peer written in JavaScript represents exactly (ids, sequence numbers)."""

MAX_INT_DIGITS = 20
"""Digits of an integer literal.  No field takes an integer beyond ``MAX_SAFE_INT`` (16 digits),
and a float field given as an integer is in m, rad or s: 20 digits leave room for any real value
while the parser never builds (or prints) a number thousands of digits long."""

ROTATION_TOL = 1e-6
"""Tolerance on ``|R^T R - I|`` (max entry) and ``|det R - 1|`` of a pose's rotation part: float64
rotations computed from angles are good to ~1e-15; 1e-6 accepts values printed with 7+ digits."""
