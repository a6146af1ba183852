"""The UR emulator in a subprocess (``cospace sim --protocol ur``) and the UR adapter in front
of it, over loopback.  ur-rtde's constructors hold the GIL while they connect, so the emulator
cannot be served from the test process.

Each rig takes two fresh loopback addresses (127.77.x.y): ur-rtde always dials port 30004, so
arms (and concurrent test runs) are told apart by address.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from cospace.deploy import cell_file
from cospace.robots.cell import CellConfig, load_cell

SPEED = 4.0
"""Controller (sim) seconds per wall second."""

try:
    import rtde_receive  # noqa: F401

    HAVE_UR_RTDE = True
except ImportError:  # pragma: no cover - depends on the platform's wheels
    HAVE_UR_RTDE = False

needs_ur_rtde = pytest.mark.skipif(
    not HAVE_UR_RTDE,
    reason="ur-rtde is not installed (cospace[ur]: wheels for CPython 3.11/3.12 on Linux x86_64)",
)


def free_hosts() -> tuple[str, str]:
    """Two loopback addresses whose port 30004 is free."""
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    while True:
        base = (77, rng.randrange(1, 250), rng.randrange(1, 250))
        hosts = tuple(f"127.{base[0]}.{base[1]}.{base[2] + i}" for i in (0, 1))
        try:
            for h in hosts:
                with socket.socket() as s:
                    s.bind((h, 30004))
        except OSError:
            continue
        return hosts[0], hosts[1]


def rig_cell(
    tmp: Path,
    hosts: tuple[str, str],
    extra: str = "",
    *,
    strip_watchdog: bool = False,
    watchdog_hz: float | None = None,
) -> Path:
    """ur_pair with its controllers at ``hosts`` and ephemeral-looking adapter ports
    (``strip_watchdog``: without the arms' ``watchdog_register``; ``watchdog_hz``: another
    ``watchdog_min_hz``, in simulated time)."""
    text = cell_file("ur_pair").read_text(encoding="utf-8")
    if strip_watchdog:
        text = re.sub(r"^watchdog_(register|min_hz) = .*$", "", text, flags=re.M)
    elif watchdog_hz is not None:
        text = re.sub(
            r"^watchdog_min_hz = .*$", f"watchdog_min_hz = {watchdog_hz!r}", text, flags=re.M
        )
    text = text.replace('host = "127.0.0.1"', f'host = "{hosts[0]}"')
    text = text.replace('host = "127.0.0.2"', f'host = "{hosts[1]}"')
    text = re.sub(r"listen_port = \d+", "listen_port = 0", text)
    path = tmp / "ur_rig.toml"
    path.write_text(text + extra, encoding="utf-8")
    return path


class Emulator:
    """``cospace sim --protocol ur`` in a subprocess."""

    def __init__(self, cell_path: Path, *extra: str) -> None:
        self.cell_path = cell_path
        self.cell: CellConfig = load_cell(cell_path)
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cospace.server.cli",
                "sim",
                "--protocol",
                "ur",
                "--cell",
                str(cell_path),
                "--speed",
                str(SPEED),
                "--log-level",
                "warning",
                *extra,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.summary: dict[str, Any] | None = None

    def wait_ready(self, timeout: float = 60.0) -> None:
        hosts = [a.ur.host for a in self.cell.arms if a.ur is not None]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the emulator exited: {self.proc.stderr.read()}")  # type: ignore[union-attr]
            try:
                for h in hosts:
                    with socket.create_connection((h, 30004), timeout=0.2):
                        pass
                return
            except OSError:
                time.sleep(0.1)
        raise TimeoutError("the UR emulator did not listen")

    def finish(self) -> dict[str, Any]:
        if self.summary is None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
            out, err = self.proc.communicate(timeout=30)
            lines = [ln for ln in out.splitlines() if ln.startswith("{")]
            assert lines, f"no summary; stderr: {err[-2000:]}"
            self.summary = json.loads(lines[-1])
        return self.summary

    def kill(self) -> None:
        with contextlib.suppress(Exception):
            self.proc.kill()
            self.proc.communicate(timeout=10)


async def start_emulator(
    tmp: Path,
    *extra: str,
    cell_extra: str = "",
    strip_watchdog: bool = False,
    watchdog_hz: float | None = None,
) -> Emulator:
    cell = rig_cell(
        tmp, free_hosts(), cell_extra, strip_watchdog=strip_watchdog, watchdog_hz=watchdog_hz
    )
    emu = Emulator(cell, *extra)
    await asyncio.to_thread(emu.wait_ready)
    return emu
