"""Coverage-guided fuzzing of a live daemon with atheris (libFuzzer).

Run as ``python -m tests.fuzz.atheris_daemon -runs=N [-seed=S] [CORPUS_DIR ...]`` from the
repository root.  The protocol layer and the daemon's session code are instrumented, so inputs
that reach new branches of the framing, the decoders or the request handling are kept and
mutated further.  Each input goes to :meth:`tests.fuzz.live_daemon.LiveDaemon.attack`; a failed
check raises, which atheris reports as a crash (non-zero exit, the input saved as
``crash-*``).  libFuzzer ends the process from C (no Python ``atexit``), so the end-of-run
checks (:meth:`LiveDaemon.finish`) run inside the target, at the last of the ``-runs`` inputs
and every :data:`FINISH_EVERY` inputs before it, and print a JSON summary line
``FUZZ-SUMMARY {...}``.  :func:`seed_corpus` writes seeds covering every mode and role.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import atheris

# The planner core is imported first, so it is not instrumented: atheris's comparison hooks
# keep the numpy arrays of its element comparisons alive (the process grew by ~10 MB per 1000
# inputs), and the core's rules are verified elsewhere; the protocol layer and the session code
# are what hostile bytes reach.
import cospace.server.core.methods
import cospace.server.core.planner

with atheris.instrument_imports(include=["cospace.protocol", "cospace.server.daemon"]):
    import cospace.protocol.framing
    import cospace.server.daemon.session  # noqa: F401

from tests.fuzz.live_daemon import TEMPLATES, LiveDaemon

FINISH_EVERY = 250
"""Inputs between two runs of the end-of-run checks."""
LIVE = LiveDaemon()
RUNS = 0


def one_input(data: bytes) -> None:
    """The fuzz target: one hostile input (and the end-of-run checks when due)."""
    LIVE.attack(data)
    if LIVE.inputs == RUNS or LIVE.inputs % FINISH_EVERY == 0:
        summary = LIVE.finish()
        print("FUZZ-SUMMARY " + json.dumps(summary), flush=True)


def seed_corpus(directory: Path) -> list[Path]:
    """Seeds for every (mode, role) of :func:`~tests.fuzz.live_daemon.hostile_input`."""
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for mode in range(7):
        for role in range(3):
            for pick in (0, 3, 5):
                body = bytes([pick, 7, 2]) + TEMPLATES[pick % len(TEMPLATES)]
                path = directory / f"seed-{mode}-{role}-{pick}"
                path.write_bytes(bytes([mode * 3 + role]) + body)
                out.append(path)
    return out


def main() -> None:
    """Start the daemon, then hand over to libFuzzer (``-runs=N`` is required)."""
    global RUNS
    runs = [a for a in sys.argv if a.startswith("-runs=")]
    if not runs:
        raise SystemExit("give -runs=N: the end-of-run checks run at the last input")
    RUNS = int(runs[-1].split("=", 1)[1])
    for arg in sys.argv[1:]:
        if arg.startswith("-seed_corpus="):
            seed_corpus(Path(arg.split("=", 1)[1]))
    argv = [a for a in sys.argv if not a.startswith("-seed_corpus=")]
    LIVE.start()
    atheris.Setup(argv, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
