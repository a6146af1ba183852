"""The daemon's audit log: one JSON object per line, appended, of who did what.

Every record has ``ts`` (Unix time, s), ``t`` (planner time, s), ``kind``, ``session`` (the
session's serial number), ``peer``, ``role`` and ``arm`` (``None`` where they do not apply),
plus fields of its kind:

==================== ======================================================================
kind                 extra fields
==================== ======================================================================
session_open         (none)
hello_ok             ``client``
hello_refused        ``rc``, ``code``, ``reason`` (``role``/``arm`` as asked for)
ownership_taken      ``client``
ownership_released   ``reason``
command              ``op``, ``id`` (wire id), ``cmd`` (planner id), ``rc``, ``code``
rejection            ``op``, ``id``, ``rc``, ``code``, ``reason`` (refused before reaching
                     the planner: not owner, no hello yet, not implemented)
fault                ``code``, ``reason``, ``active``, ``source`` (``planner``/``controller``)
release              ``cmd`` (planner id of the application command), ``controller_cmd``
recovery_started     ``recovered``, ``in_flight``, ``previous_clean`` (after an unclean stop)
position_read_back   ``q`` (rad), ``elements`` (reservation rebuilt from it)
recovery_complete    ``state_was`` (``starting``/``recovering``), ``took_s`` (planner s)
recovered_reported   ``cmd``, ``wire``, ``in_flight`` (a ``daemon_restarted`` failure sent)
session_closed       (none)
==================== ======================================================================

The file is opened in append mode (earlier runs' records are never touched) and flushed after
every record (not fsynced: a crash of the host may lose the last records, a crash of the
daemon does not).  Writing never raises into the daemon: an I/O error is logged as a warning
and the record is dropped.

**Bounded**: when the file reaches :data:`MAX_BYTES` (100 MiB) it is rotated: renamed to
``FILE.1`` (replacing an older ``FILE.1``) and a new ``FILE`` is started, with a warning.  So
the log uses at most about twice the limit on disk and always keeps the most recent records —
what an investigation needs — rather than stopping and losing them.
"""

from __future__ import annotations

import json
import logging
import os
import time
from typing import IO, Any

log = logging.getLogger("cospace.audit")

MAX_BYTES = 100 * 1024 * 1024
"""Size (bytes) at which the audit file is rotated to ``FILE.1``."""

KINDS = frozenset(
    {
        "session_open",
        "hello_ok",
        "hello_refused",
        "ownership_taken",
        "ownership_released",
        "command",
        "rejection",
        "fault",
        "session_closed",
    }
)


class AuditLog:
    """Append-only JSON-lines audit log (see module docstring); ``path=None`` disables it.

    Args:
        path: the file (created if missing, appended to otherwise).
        max_bytes: rotation size (default :data:`MAX_BYTES`).
    """

    def __init__(self, path: str | None, *, max_bytes: int = MAX_BYTES) -> None:
        self.path = path
        self.max_bytes = max_bytes
        self._file: IO[str] | None = None
        self._size = 0
        self._failed = False
        """An I/O error was logged; further errors are not logged again until a write works."""

    @property
    def enabled(self) -> bool:
        return self.path is not None

    def _open(self) -> IO[str] | None:
        if self._file is None and self.path is not None:
            f = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - kept open
            self._file = f
            self._size = f.tell()
        return self._file

    def _rotate(self) -> None:
        assert self.path is not None
        self.close()
        log.warning(
            "audit log %s reached %d bytes: rotated to %s.1", self.path, self.max_bytes, self.path
        )
        os.replace(self.path, self.path + ".1")

    def record(
        self,
        kind: str,
        *,
        t: float,
        session: int | None = None,
        peer: str | None = None,
        role: str | None = None,
        arm: str | None = None,
        **fields: Any,
    ) -> None:
        """Append one record; never raises."""
        if self.path is None:
            return
        rec: dict[str, Any] = {
            "ts": round(time.time(), 6),
            "t": round(t, 6),
            "kind": kind,
            "session": session,
            "peer": peer,
            "role": role,
            "arm": arm,
        }
        rec.update(fields)
        try:
            line = json.dumps(rec, default=str) + "\n"
            n = len(line.encode("utf-8"))
            f = self._open()
            if f is None:
                return
            if self._size > 0 and self._size + n > self.max_bytes:
                self._rotate()
                f = self._open()
                assert f is not None
            f.write(line)
            f.flush()
            self._size += n
            self._failed = False
        except (OSError, ValueError, TypeError) as err:
            if not self._failed:
                log.warning("audit log %s: record %s dropped: %s", self.path, kind, err)
            self._failed = True
            self.close()

    def close(self) -> None:
        """Close the file (the next record reopens it)."""
        f, self._file = self._file, None
        if f is not None:
            try:
                f.close()
            except OSError as err:
                log.warning("audit log %s: close failed: %s", self.path, err)
