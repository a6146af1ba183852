"""Planner and relay latencies (``cospace bench latency``), measured, not asserted.

- ``admission_us``: ``Planner.submit`` of a 300 mm straight move (path sampling, IK, occupancy,
  reservation check and release) on the paper cell, the other arm standing outside, with the
  sweep and occupancy caches emptied first (cold; :meth:`CellModel.clear_caches`);
  ``admission_repeat_us``: the same moves repeated, their sweeps from the cache (a cyclic
  program's second round);
- ``feedback_us``: ``Planner.feedback`` during that motion (progress along the path, release);
- ``deadlock_us``: the deadlock check (wait-for graph) with one arm waiting on the other;
- ``relay_us`` (:func:`daemon_relay_latency`): over real loopback sockets, from an application
  writing ``movePTPJointAbs`` to the (fake, instantly answering) controller reading it, under
  asyncio and uvloop, with 2 and 8 connected clients (one application streaming moves, the
  rest observers streaming queries from another process, as observers in a cell are other
  programs); the moves alternate between two targets, so from the second round their sweeps
  come from the cache, as in a cyclic program; ``relay_cold_us`` (uvloop, 8 clients) empties it
  first (the warm figures leave out the first round, one move to each target, whose sweeps
  are computed then).  :func:`relay_latency` is the same with the observers, the application
  and the fake controllers as ``Client`` objects in the daemon's own event loop: their own
  message building and parsing is then counted too.

Each figure is ``{"p50", "p99", "max"}`` in microseconds.  The relay daemons run with the
per-session request rate limit lifted (:func:`unlimited_requests`): the observers ask as fast as
they are answered, thousands of queries a second, and the application sends a move per
millisecond, both far past ``network.max_requests_per_s``; limited, the observers would be
refused (and stop) and the application's moves refused after a few hundred, so the daemon
would not be measured under the load the figure names.
"""

from __future__ import annotations

import asyncio
import sys
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import numpy as np

from cospace.protocol.commands import PtpMove
from cospace.robots.cell import CellConfig
from cospace.robots.frames import tool_pose_mm_deg
from cospace.server.core.actions import Release
from cospace.server.core.cell_model import CellModel
from cospace.server.core.methods import make_method
from cospace.server.core.planner import Planner
from cospace.server.harness.relay_peer import fake_controllers
from cospace.server.harness.scenario_setup import start_configuration

VIEW_START_TIMEOUT_S = 60.0
"""Wall seconds ``cospace view`` may take to build its cell model and connect."""

Stats = dict[str, float]

A1 = (180.0, -300.0, 200.0, 0.0, 0.0, 0.0)
B1 = (480.0, -300.0, 200.0, 0.0, 0.0, 0.0)
"""arm1's 300 mm move (mm, deg): along x on its own side."""
P2 = (300.0, 250.0, 330.0, 0.0, 0.0, 0.0)
"""arm2's standing pose."""


def stats(samples_us: list[float]) -> Stats:
    """p50 / p99 / max of samples (µs)."""
    a = np.asarray(samples_us)
    return {
        "p50": round(float(np.percentile(a, 50)), 1),
        "p99": round(float(np.percentile(a, 99)), 1),
        "max": round(float(a.max()), 1),
    }


def planner_latencies(
    cell: CellModel, method: str, repeat: int = 200, cold: bool = True
) -> dict[str, Stats]:
    """Admission, feedback and deadlock-check latencies of ``method`` on ``cell`` (µs); see
    :func:`planner_figures` for ``cold``."""
    qa = start_configuration(cell, "arm1", A1)
    q2 = start_configuration(cell, "arm2", P2)
    targets = [tool_pose_mm_deg(*B1), tool_pose_mm_deg(*A1)]
    return planner_figures(cell, method, "arm1", qa, targets, {"arm2": q2}, repeat, cold)


def planner_figures(
    cell: CellModel,
    method: str,
    mover: str,
    q_start: np.ndarray,
    targets: list[np.ndarray],
    standing: dict[str, np.ndarray],
    repeat: int,
    cold: bool = True,
) -> dict[str, Stats]:
    """Admission, feedback and deadlock-check latencies (µs) of ``method`` on ``cell``.

    ``mover`` starts at ``q_start`` (rad) and is sent to the tool poses ``targets`` (4x4 in W,
    m) in turn, ``repeat`` times; every other arm stands at its configuration in ``standing``.
    Each move must be released at once (RuntimeError otherwise): admission is timed on a free
    path.  Feedback is timed on every other sample of the released sweep.  ``cold``: the cell's
    sweep cache is emptied before every submit, so admission samples, solves and occupies the
    path every time (else the repeated moves come from the cache after their first round), and
    its occupancy cache too (:meth:`CellModel.clear_caches`).  Not ``cold``, the first round
    (one move to each target, whose sweeps are computed then) is left out of the admission
    figure when there are more.
    """
    p = Planner(cell, make_method(method))
    p.feedback(mover, q_start, 0.0, seq=0)
    for name, q in standing.items():
        p.feedback(name, q, 0.0, seq=0)
    adm: list[float] = []
    fb: list[float] = []
    dl: list[float] = []
    now = 0.0
    seq = 0
    for i in range(repeat):
        now += 1.0
        cmd = PtpMove(f"m{i}", X_WT=targets[i % len(targets)])
        if cold:
            cell.clear_caches()
        t0 = time.perf_counter_ns()
        acts = p.submit(mover, cmd, now)
        adm.append((time.perf_counter_ns() - t0) / 1e3)
        rel = [a for a in acts if isinstance(a, Release)]
        if not rel:
            raise RuntimeError("benchmark move was not released")
        sweep = p.arm(mover).inflight_sweep
        samples = sweep.q if sweep is not None else np.stack([q_start])
        for q in samples[1:-1:2]:
            seq += 1
            now += 0.05
            t0 = time.perf_counter_ns()
            p.feedback(mover, q, now, seq=seq)
            fb.append((time.perf_counter_ns() - t0) / 1e3)
            for name, qs in standing.items():
                p.feedback(name, qs, now, seq=seq)
        p.motion_done(mover, rel[0].command.id, now)
        t0 = time.perf_counter_ns()
        find = getattr(p.method, "find_deadlock", None)
        if find is not None:
            find(now)
        else:
            p.tick(now)
        dl.append((time.perf_counter_ns() - t0) / 1e3)
    if not cold and len(adm) > len(targets):
        adm = adm[len(targets) :]  # the first round computed its sweeps: not from the cache
    return {
        "admission_us": stats(adm),
        "feedback_us": stats(fb or [0.0]),
        "deadlock_us": stats(dl),
    }


# ------------------------------------------------------------------------------- relay
async def _start_view(cell_path: Path, port: int) -> asyncio.subprocess.Process:
    """``cospace view`` of ``cell_path`` observing the daemon on ``port``, in its own process
    (as a person would run it), its page on a free loopback port."""
    return await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "cospace.server.cli",
        "view",
        "--cell",
        str(cell_path),
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--http-port",
        "0",
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )


async def relay_latency(
    config: CellConfig,
    cell: CellModel,
    clients: int,
    moves: int,
    cold: bool = False,
    view_cell: Path | None = None,
) -> Stats:
    """Application write -> controller read latency (µs) through the daemon on loopback
    (``cold``: the sweep cache emptied before each move, so every admission computes;
    ``view_cell``: with a live ``cospace view`` of that cell file connected as one more
    observer of every arm)."""
    from cospace.clients.client import connect
    from cospace.server.daemon.service import PlannerDaemon

    q = {
        "arm1": start_configuration(cell, "arm1", A1),
        "arm2": start_configuration(cell, "arm2", P2),
    }
    q1b = start_configuration(cell, "arm1", B1)
    arrivals: dict[str, float] = {}
    servers, ports = await fake_controllers(arrivals, q)
    daemon = PlannerDaemon(
        unlimited_requests(config),
        host="127.0.0.1",
        port=0,
        cell=cell,
        controllers={a: ("127.0.0.1", p) for a, p in ports.items()},
    )
    await daemon.start()
    try:
        while any(r.q is None for r in daemon.planner.arms):
            await asyncio.sleep(0.01)
        creds = config.network.credentials
        app = await connect(
            "127.0.0.1", daemon.port, role="application", arm="arm1", credential=creds.get("arm1")
        )
        observers = [
            await connect(
                "127.0.0.1",
                daemon.port,
                role="observer",
                arm="arm2",
                credential=config.network.observer_credential,
            )
            for _ in range(max(0, clients - 1))
        ]
        view = None
        if view_cell is not None:
            view = await _start_view(view_cell, daemon.port)
            async with asyncio.timeout(VIEW_START_TIMEOUT_S):  # until its observer is there
                while len(daemon.core.observers_of("arm1")) == 0:
                    await asyncio.sleep(0.05)
        stop = asyncio.Event()

        async def load(c: Any) -> None:
            while not stop.is_set():
                await c.getFeedbackPosJoint()

        loaders = [asyncio.get_running_loop().create_task(load(o)) for o in observers]
        lat: list[float] = []
        for i in range(moves):
            target = q1b if i % 2 == 0 else q["arm1"]
            if cold:
                cell.clear_sweep_cache()
            t0 = time.perf_counter()
            cid = await app.movePTPJointAbs(target)
            await app.wait_done(cid, timeout=10.0)
            key = next((k for k in arrivals if k.endswith(f":{cid}")), None)
            if key is not None:
                lat.append((arrivals.pop(key) - t0) * 1e6)
        stop.set()
        for t in loaders:
            t.cancel()
        for c in [app, *observers]:
            await c.close()
        if view is not None:
            view.terminate()
            await view.wait()
    finally:
        await daemon.shutdown(drain_timeout=1.0)
        for srv in servers:
            srv.close()
    return stats(warm(lat, cold))


FIRST_ROUND = 2
"""Moves of the relay's first round (one to each of its two targets): their sweeps are computed
then, so a warm figure leaves them out (when there are more)."""


def warm(lat: list[float], cold: bool) -> list[float]:
    """The samples a warm (``cold`` False) relay figure is made of: all but the first round."""
    return lat if cold or len(lat) <= FIRST_ROUND else lat[FIRST_ROUND:]


UNLIMITED_REQUESTS_PER_S = 1e9
"""The request rate per session the relay daemons allow (see the module docstring)."""


def unlimited_requests(config: CellConfig) -> CellConfig:
    """``config`` with ``network.max_requests_per_s`` lifted to :data:`UNLIMITED_REQUESTS_PER_S`."""
    net = config.network.model_copy(update={"max_requests_per_s": UNLIMITED_REQUESTS_PER_S})
    return config.model_copy(update={"network": net})


async def daemon_relay_latency(
    config: CellConfig,
    cell: CellModel,
    clients: int,
    moves: int,
    cold: bool = False,
    view_cell: Path | None = None,
    load_rate: list[float] | None = None,
) -> Stats:
    """The daemon's own relay latency (µs): from the application's bytes written to the
    controller's bytes read, with the daemon alone in this process's event loop.

    The application and the fake controllers run in a process of their own
    (:mod:`cospace.server.harness.relay_peer`: a raw peer writing pre-encoded
    ``movePTPJointAbs`` lines, controllers stamping arrival when they read the bytes), and the
    ``clients - 1`` observers streaming queries in another
    (:mod:`cospace.server.harness.observer_load`), as in a cell, where applications, observers
    and controllers are other programs.  What is measured is the daemon's work (decode,
    admission, release, encode, and answering the observers meanwhile), its loop, and
    loopback.  ``cold``: the daemon's sweep cache is emptied before each move; ``view_cell``:
    with a live ``cospace view`` of that cell file (its own process) connected as one more
    observer of every arm.  ``load_rate``, if given, gets the observers' answered queries per
    second over the run appended (they query as fast as they are answered, so the rate says
    how much load the daemon carried while it relayed).
    """
    import json
    import sys

    from cospace.server.daemon.service import PlannerDaemon

    q = {
        "arm1": start_configuration(cell, "arm1", A1),
        "arm2": start_configuration(cell, "arm2", P2),
    }
    q1b = start_configuration(cell, "arm1", B1)
    peer = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "cospace.server.harness.relay_peer",
        stdin=asyncio.subprocess.PIPE,
        stdout=asyncio.subprocess.PIPE,
    )
    assert peer.stdin is not None and peer.stdout is not None
    to_peer, from_peer = peer.stdin, peer.stdout

    async def said() -> dict[str, Any]:
        line = await asyncio.wait_for(from_peer.readline(), 60.0)
        if not line:
            raise RuntimeError("the relay peer ended early")
        got: dict[str, Any] = json.loads(line)
        return got

    def say(msg: dict[str, Any]) -> None:
        to_peer.write(json.dumps(msg).encode() + b"\n")

    say({"q": {arm: [float(x) for x in v] for arm, v in q.items()}})
    ports = (await said())["ports"]
    daemon = PlannerDaemon(
        unlimited_requests(config),
        host="127.0.0.1",
        port=0,
        cell=cell,
        controllers={a: ("127.0.0.1", int(p)) for a, p in ports.items()},
    )
    await daemon.start()
    load: asyncio.subprocess.Process | None = None
    view: asyncio.subprocess.Process | None = None
    t_go = time.perf_counter()
    try:
        while any(r.q is None for r in daemon.planner.arms):
            await asyncio.sleep(0.01)
        if view_cell is not None:  # first: the observers' rate then counts the relay only
            view = await _start_view(view_cell, daemon.port)
            async with asyncio.timeout(VIEW_START_TIMEOUT_S):  # until its observer is there
                while len(daemon.core.observers_of("arm1")) == 0:
                    await asyncio.sleep(0.05)
        if clients > 1:
            cmd = [
                sys.executable,
                "-m",
                "cospace.server.harness.observer_load",
                "--port",
                str(daemon.port),
                "--clients",
                str(clients - 1),
                "--arm",
                "arm2",
            ]
            if config.network.observer_credential is not None:
                cmd += ["--credential", config.network.observer_credential]
            load = await asyncio.create_subprocess_exec(
                *cmd, stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE
            )
            assert load.stdout is not None
            line = await asyncio.wait_for(load.stdout.readline(), 60.0)
            if line.strip() != b"ready":
                raise RuntimeError(f"observer load did not start: {line!r}")
        t_go = time.perf_counter()
        say(
            {
                "go": {
                    "port": daemon.port,
                    "credential": config.network.credentials.get("arm1"),
                    "targets": [[float(x) for x in q1b], [float(x) for x in q["arm1"]]],
                    "moves": moves,
                    "ask": cold,
                }
            }
        )
        while True:
            msg = await said()
            if "before" in msg:  # cold: empty the cache, then let the move go
                cell.clear_sweep_cache()
                say({"ok": msg["before"]})
                continue
            if "error" in msg:
                raise RuntimeError(f"relay peer: {msg['error']}")
            lat = [float(x) for x in msg["latencies_us"]]
            break
    finally:
        if view is not None:
            view.terminate()
            await view.wait()
        if load is not None:
            assert load.stdin is not None and load.stdout is not None
            load.stdin.close()
            tail = (await load.stdout.read()).decode(errors="replace").split()
            await load.wait()
            if load_rate is not None and len(tail) >= 2 and tail[-2] == "answered":
                load_rate.append(int(tail[-1]) / max(time.perf_counter() - t_go, 1e-9))
        await daemon.shutdown(drain_timeout=1.0)  # before its controllers go away
        to_peer.close()
        await peer.wait()
    return stats(warm(lat, cold))


def run_relay(loop_kind: str, main: Callable[[], Coroutine[Any, Any, Stats]]) -> Stats:
    """Run ``main`` on asyncio or uvloop."""
    if loop_kind == "uvloop":
        import uvloop

        return uvloop.run(main())
    return asyncio.run(main())
