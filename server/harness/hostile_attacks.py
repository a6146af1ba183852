"""The attacking side of ``cospace verify hostile`` (:mod:`cospace.server.harness.hostile`):
each attack runs in a child process of its own (``python -m
cospace.server.harness.hostile_attacks --attack NAME``), so the attacker's CPU is not the
legitimate application's, and prints what it did and what it was told as one JSON line.  Only
the standard library is imported here (a child starts in a fraction of a second), and only
loopback addresses are used.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import socket
import struct
import sys
import time
from dataclasses import dataclass
from typing import Any

HOST = "127.0.0.1"
IDLE_REOPEN_S = 0.1
"""An idle attacker socket closed by the daemon is reopened after this (wall s)."""
MAX_CONNECTIONS_PER_CLIENT = 2000
"""Bound on the connections one attacking client opens over an attack."""

ATTACKS = (
    "flood without hello",
    "flood as observer",
    "idle before hello",
    "connect storm",
    "non-readers",
    "oversized and malformed",
)


@dataclass(frozen=True)
class Plan:
    """Sizes and durations (wall s) of the attacks."""

    flood_clients: int = 3
    flood_s: float = 20.0
    idle_sockets: int = 64
    idle_s: float = 15.0
    storm_connections: int = 500
    storm_read_s: float = 5.0
    non_readers: int = 8
    non_reader_s: float = 10.0
    malformed_s: float = 5.0
    settle_s: float = 10.0
    speed: float = 1.0


def _rst(writer: asyncio.StreamWriter) -> None:
    """Close with a TCP reset (SO_LINGER 0), as a killed process does."""
    sock = writer.get_extra_info("socket")
    with contextlib.suppress(OSError, AttributeError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    writer.transport.abort()


def _hello_line(credential: str | None) -> bytes:
    msg = {"v": 1, "id": "h", "op": "hello", "role": "observer", "credential": credential}
    return json.dumps(msg).encode() + b"\n"


class Seen:
    """What attacking clients were told: reply codes, closing events, closes without one."""

    def __init__(self) -> None:
        self.codes: dict[str, int] = {}
        self.closing: dict[str, int] = {}
        self.closed_with_reason = 0
        self.closed_silently = 0
        self.reasons: set[str] = set()

    def take(self, line: bytes) -> bool:
        """Count one line; True if it was a ``closing`` event."""
        try:
            msg = json.loads(line)
        except ValueError:
            return False
        if not isinstance(msg, dict):
            return False
        if msg.get("event") == "closing":
            code = str(msg.get("code"))
            self.closing[code] = self.closing.get(code, 0) + 1
            self.reasons.add(str(msg.get("reason"))[:120])
            return True
        if "re" in msg:
            code = str(msg.get("code"))
            self.codes[code] = self.codes.get(code, 0) + 1
        return False

    async def read(
        self, reader: asyncio.StreamReader, until: float, answer: bytes | None = None
    ) -> str:
        """Read until EOF or a reset (``closed``), wall time ``until`` or a line containing
        ``answer`` (``open``); closes by the daemon are counted with or without a reason."""
        told = False
        try:
            while True:
                left = until - time.monotonic()
                if left <= 0:
                    return "open"
                try:
                    line = await asyncio.wait_for(reader.readline(), left)
                except TimeoutError:
                    return "open"
                if not line:
                    break
                told = self.take(line) or told
                if answer is not None and answer in line:
                    return "open"
        except (ConnectionError, OSError, ValueError):
            pass  # a reset after the daemon told (or not) why
        if told:
            self.closed_with_reason += 1
        else:
            self.closed_silently += 1
        return "closed"

    def as_json(self) -> dict[str, Any]:
        return {
            "reply_codes": dict(sorted(self.codes.items())),
            "closing_events": dict(sorted(self.closing.items())),
            "closed_with_reason": self.closed_with_reason,
            "closed_silently": self.closed_silently,
            "reasons": sorted(self.reasons)[:6],
        }


async def attack_flood(port: int, clients: int, seconds: float, credential: str | None,
                       hello: bool) -> dict[str, Any]:  # fmt: skip
    """``clients`` clients flood ``getStatus`` for ``seconds``, reading replies, reconnecting."""
    seen = Seen()
    batch = b"".join(b'{"v":1,"id":%d,"op":"getStatus"}\n' % i for i in range(100))
    t_end = time.monotonic() + seconds
    sent = [0]
    connections = [0]

    async def one() -> None:
        n = 0
        while time.monotonic() < t_end and n < MAX_CONNECTIONS_PER_CLIENT:
            n += 1
            connections[0] += 1
            try:
                reader, writer = await asyncio.open_connection(HOST, port)
            except OSError:
                await asyncio.sleep(0.05)
                continue
            reading = asyncio.get_running_loop().create_task(seen.read(reader, t_end + 1.0))
            try:
                if hello:
                    writer.write(_hello_line(credential))
                while time.monotonic() < t_end and not reading.done():
                    writer.write(batch)
                    sent[0] += 100
                    await asyncio.wait_for(writer.drain(), 1.0)
            except (ConnectionError, OSError, TimeoutError):
                pass
            if not reading.done():
                _rst(writer)  # at the end: a reset with unread replies, as a killed client
            with contextlib.suppress(Exception):
                await asyncio.wait_for(reading, 2.0)
            _rst(writer)

    await asyncio.gather(*(one() for _ in range(clients)))
    return {
        "size": {"clients": clients, "lines_sent": sent[0], "connections": connections[0]},
        "seen": seen.as_json(),
    }


async def attack_idle(port: int, sockets: int, seconds: float) -> dict[str, Any]:
    """``sockets`` connections that never send, held ``seconds``; reopened when closed."""
    seen = Seen()
    t_end = time.monotonic() + seconds
    opened = [0]
    writers: list[asyncio.StreamWriter] = []

    async def one() -> None:
        n = 0
        while time.monotonic() < t_end and n < MAX_CONNECTIONS_PER_CLIENT:
            n += 1
            try:
                reader, writer = await asyncio.open_connection(HOST, port)
            except OSError:
                await asyncio.sleep(IDLE_REOPEN_S)
                continue
            opened[0] += 1
            writers.append(writer)
            if await seen.read(reader, t_end) == "open":
                return
            writer.close()
            await asyncio.sleep(IDLE_REOPEN_S)

    await asyncio.gather(*(one() for _ in range(sockets)))
    for w in writers:
        w.close()
    return {"size": {"sockets": sockets, "connections": opened[0]}, "seen": seen.as_json()}


async def attack_storm(port: int, connections: int, read_s: float) -> dict[str, Any]:
    """``connections`` simultaneous connects; each reads what it is told for ``read_s``."""
    seen = Seen()
    failed: list[str] = []
    held = [0]
    writers: list[asyncio.StreamWriter] = []

    async def one() -> None:
        try:
            reader, writer = await asyncio.wait_for(asyncio.open_connection(HOST, port), 10.0)
        except (OSError, TimeoutError) as err:
            failed.append(type(err).__name__)
            return
        writers.append(writer)
        if await seen.read(reader, time.monotonic() + read_s) == "open":
            held[0] += 1

    await asyncio.gather(*(one() for _ in range(connections)))
    for w in writers:
        w.close()
    return {
        "size": {"connections": connections},
        "connect_failed": len(failed),
        "still_open_after_read": held[0],
        "seen": seen.as_json(),
    }


async def attack_non_readers(port: int, clients: int, seconds: float,
                             credential: str | None) -> dict[str, Any]:  # fmt: skip
    """``clients`` clients (half observers) send requests for ``seconds`` and never read."""
    batch = b"".join(b'{"v":1,"id":%d,"op":"getStatus"}\n' % i for i in range(100))
    t_end = time.monotonic() + seconds
    sent = [0]
    cut = [0]

    async def one(k: int) -> None:
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # keep little in the kernel
        sock.setblocking(False)
        await asyncio.get_running_loop().sock_connect(sock, (HOST, port))
        _reader, writer = await asyncio.open_connection(sock=sock)
        try:
            if k % 2:
                writer.write(_hello_line(credential))
            while time.monotonic() < t_end:
                writer.write(batch)
                sent[0] += 100
                try:
                    await asyncio.wait_for(writer.drain(), max(0.01, t_end - time.monotonic()))
                except TimeoutError:
                    continue
        except (ConnectionError, OSError):
            cut[0] += 1
        finally:
            _rst(writer)

    await asyncio.gather(*(one(k) for k in range(clients)))
    return {
        "size": {"clients": clients, "observers": clients // 2, "lines_sent": sent[0]},
        "cut_by_daemon": cut[0],
    }


MALFORMED: tuple[tuple[str, bytes], ...] = (
    ("10 MB line", b'{"v":1,"id":1,"op":"getState","pad":"' + b"x" * 10_000_000 + b'"}\n'),
    ("deep nesting", b'{"v":1,"id":2,"op":' + b"[" * 5000 + b"]" * 5000 + b"}\n"),
    ("binary", bytes(range(256)) * 8 + b"\n"),
    ("NaN", b'{"v":1,"id":3,"op":"movePTPJointAbs","jointPoints":[0,NaN,0,0,0,0]}\n'),
    ("5000 digits", b'{"v":1,"id":4,"op":"dwell","seconds":' + b"9" * 5000 + b"}\n"),
    ("1e308", b'{"v":1,"id":5,"op":"movePTPJointAbs","jointPoints":[1e308,0,0,0,0,0]}\n'),
    ("wrong types", b'{"v":true,"id":[1],"op":{"x":1},"seconds":"a"}\n'),
    ("not an object", b"[1,2,3]\n"),
    ("truncated", b'{"v":1,"id":6,"op":"getSt'),
)


async def attack_malformed(port: int, seconds: float, credential: str | None) -> dict[str, Any]:
    """Each kind of bad input on a new connection, before and after hello, for ``seconds``."""
    seen = Seen()
    t_end = time.monotonic() + seconds
    sent = 0
    unanswered: set[str] = set()
    while time.monotonic() < t_end:
        for i, (kind, payload) in enumerate(MALFORMED):
            for with_hello in (False, True):
                try:
                    reader, writer = await asyncio.open_connection(HOST, port, limit=1 << 20)
                except OSError:
                    continue
                sent += 1
                before = sum(seen.codes.values()) + sum(seen.closing.values())
                try:
                    if with_hello:
                        writer.write(_hello_line(credential))
                    writer.write(payload)
                    writer.write(b'\n{"v":1,"id":"end-%d","op":"getState"}\n' % i)
                    await asyncio.wait_for(writer.drain(), 5.0)
                except (ConnectionError, OSError, TimeoutError):
                    pass
                end = b'"re":"end-%d"' % i
                state = await seen.read(reader, time.monotonic() + 2.0, answer=end)
                if state == "open":
                    writer.close()
                if sum(seen.codes.values()) + sum(seen.closing.values()) == before:
                    unanswered.add(f"{kind}{' after hello' if with_hello else ''}: {state}")
                _rst(writer)
    return {
        "size": {"kinds": len(MALFORMED), "inputs": sent},
        "unanswered": sorted(unanswered),
        "seen": seen.as_json(),
    }


async def _attack(name: str, port: int, plan: Plan, credential: str | None) -> dict[str, Any]:
    if name == "flood without hello":
        return await attack_flood(port, plan.flood_clients, plan.flood_s, None, hello=False)
    if name == "flood as observer":
        return await attack_flood(port, plan.flood_clients, plan.flood_s, credential, hello=True)
    if name == "idle before hello":
        return await attack_idle(port, plan.idle_sockets, plan.idle_s)
    if name == "connect storm":
        return await attack_storm(port, plan.storm_connections, plan.storm_read_s)
    if name == "non-readers":
        return await attack_non_readers(port, plan.non_readers, plan.non_reader_s, credential)
    if name == "oversized and malformed":
        return await attack_malformed(port, plan.malformed_s, credential)
    raise ValueError(f"no attack named {name!r}")


def attacker_main(argv: list[str] | None = None) -> int:
    """Entry of the attacker child process: run one attack, print its result (JSON)."""
    p = argparse.ArgumentParser(prog="python -m cospace.server.harness.hostile_attacks")
    p.add_argument("--attack", choices=ATTACKS, required=True)
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--plan", required=True, help="the Plan as JSON")
    p.add_argument("--credential", default=None)
    args = p.parse_args(argv)
    plan = Plan(**json.loads(args.plan))
    t0 = time.monotonic()
    out = asyncio.run(_attack(args.attack, args.port, plan, args.credential))
    out["attacker_wall_s"] = round(time.monotonic() - t0, 3)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(attacker_main())
