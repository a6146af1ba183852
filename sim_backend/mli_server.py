"""The emulated middle + low level as MLI controller endpoints over TCP, one per arm, in
(scaled) real time.

:class:`SimServer` wraps a :class:`~cospace.sim_backend.realtime.RealtimeSim` (the lockstep
simulator with pause / resume / stop) and drives it from the event loop's monotonic clock: sim time
is ``speed * (time.monotonic() - t0)``.  Every few ms of wall time (:data:`LOOP_PERIOD_S`) the loop
advances the simulator to that time in chunks of at most :data:`CHUNK_STEPS` sampling periods,
yielding to the event loop between chunks, so MuJoCo work does not starve the sockets; a late
loop catches up in whole sampling periods (no ground-truth check is ever skipped).

Each arm's endpoint listens at the arm's ``controller`` address (``host:port`` in the cell
file) and speaks docs/protocol.md §7:

1. the peer (normally the planner daemon) sends ``hello`` with ``role: "application"`` and the
   arm; the first such session owns the arm (a second one gets ``not_owner`` until it goes).
   ``observer`` sessions may connect too: they may query, and get every report, but may not
   command.
2. the owner sends motion requests (``movePTPJointAbs``, ``movePTPCartesianAbs``, their
   ``Rel`` forms, ``goHome``, ``openGripper`` / ``closeGripper`` / ``moveGripper`` 0 or 100,
   ``dwell``); the reply ``OK`` means accepted into the arm's queue; ``reportDone`` or
   ``reportFailed`` (``cmd`` = the request's id) follows when it ends.
3. ``reportFeedback`` (``seq`` = the measurement's index, ``t`` = sim time of the
   measurement, ``pos`` = q in rad) every ``timing.feedback_period_s`` of sim time, to the
   owner and the observers; ``reportDone`` / ``reportFailed`` carry ``feedbackSeq``, the
   index of the last measurement before the command ended; ``reportFault``
   (``code: "collision"``) to every peer of every arm when the ground truth sees two arms start
   (``active: true``) or stop (``active: false``) touching.

Times on the wire (``t``) are sim time in s since the server started.  Units: m, rad, s.

This module never imports ``server`` (the simulator knows nothing of the planner).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np
import numpy.typing as npt

from cospace.protocol import commands as cmds
from cospace.protocol import messages as m
from cospace.protocol.codes import (
    STATE_ALARMED,
    STATE_BUFFER_FULL,
    STATE_MOVING,
    STATE_SERVO_ON,
    ReturnId,
)
from cospace.protocol.endpoint import (
    CloseSession,
    CommandEnded,
    EndpointCore,
    EndpointOutput,
    Send,
)
from cospace.protocol.errors import ProtocolError
from cospace.protocol.limits import MAX_ITEMS, MAX_TEXT
from cospace.robots.cell import CellConfig
from cospace.robots.description import load_robot
from cospace.sim_backend.controller import MOTION_QUEUE_LIMIT, PathDeviation
from cospace.sim_backend.ik import ArmKinematics
from cospace.sim_backend.realtime import STOPPED_REASON, InterruptibleController, RealtimeSim
from cospace.sim_backend.sim_events import CollisionEvent, Done, Failed, Feedback, SimEvent, Started

FloatArray = npt.NDArray[np.float64]

log = logging.getLogger("cospace.sim")

SERVER_NAME = "cospace-sim/0.1.0"
"""``session.server`` in the ``hello`` reply."""
LOOP_PERIOD_S = 0.005
"""Wall-clock period (s) of the loop that advances the simulator: 5 ms keeps reports within a
sampling period of their sim time at speeds up to 2 and costs little when idle."""
CHUNK_STEPS = 5
"""Sampling periods simulated per chunk before yielding to the event loop (about 1 ms of
MuJoCo work for a two-arm cell), so sockets are served while the loop catches up."""
MAX_WRITE_BUFFER = 1 << 20
"""Bytes queued towards one peer before it is dropped as a slow reader (1 MiB is minutes of
feedback: a peer that far behind has stopped reading)."""
READ_CHUNK = 1 << 16
"""Bytes read from a socket at a time."""
CLOSE_TIMEOUT_S = 2.0
"""Wall time (s) :meth:`SimServer.stop` waits for sessions to end before cancelling them."""
COLLISION_ALARM = 1001
"""``Alarm.code`` of a ground-truth collision in ``getActiveAlarm``."""
DEFAULT_START_SEEDS: tuple[tuple[float, ...], ...] = (
    (0.0, 0.3, -0.3, 0.0, -1.2, 0.0),
    (0.0, 0.0, 0.0, 0.0, -math.pi / 2, math.pi),
)
"""IK seeds (rad) for start poses of 6R arms reaching forward and down, tried in order."""


def solve_start_q(
    cell: CellConfig,
    arm: str,
    X_WT: FloatArray,
    seeds: Sequence[Sequence[float]] = DEFAULT_START_SEEDS,
) -> FloatArray:
    """A configuration (rad, shape (nq,)) of ``arm`` with its tool at ``X_WT`` (4x4, m, in W),
    by the controller's own MuJoCo IK from each of ``seeds`` (rad) in turn, then the arm's
    ``home_q`` and zeros.  Raises ValueError if none converges within the joint limits."""
    a = cell.arm(arm)
    kin = ArmKinematics(load_robot(a.model))
    X_BT: FloatArray = np.asarray(
        np.linalg.inv(a.X_WB) @ np.asarray(X_WT, dtype=np.float64), dtype=np.float64
    )
    candidates = [np.asarray(s, dtype=np.float64) for s in seeds]
    if a.home_q is not None:
        candidates.append(a.home_q)
    candidates.append(np.zeros(kin.nq))
    for seed in candidates:
        if seed.shape != (kin.nq,):
            continue
        r = kin.solve(X_BT, seed, max_iterations=300)
        if r.converged and kin.within_limits(r.q):
            return r.q
    raise ValueError(f"{arm}: no IK solution within the joint limits for the start pose")


@dataclass(eq=False)
class _Connection:
    """One TCP connection to an arm's endpoint (the core knows it by ``number``)."""

    number: int
    writer: asyncio.StreamWriter = field(repr=False)
    closed: bool = False


class _SimBackend:
    """One emulated arm as the :class:`~cospace.protocol.endpoint.ControllerBackend` of its
    endpoint: the arm's :class:`InterruptibleController` in the shared :class:`RealtimeSim`,
    plus what the emulated controller box holds (servo power, latched alarms).

    Commands a ``stop`` or ``servoOFF`` ends are returned to the endpoint core, which reports
    them right after the request's reply.
    """

    def __init__(self, server: SimServer, arm: str, controller: InterruptibleController) -> None:
        self._server = server
        self.arm = arm
        self.controller = controller
        self.servo_on = True
        self.latched: list[m.Alarm] = []

    def now(self) -> float:
        return self._server.sim_time

    def reply_time(self) -> float:
        return self._server.clock

    def joint_position(self) -> FloatArray:
        return self._server.sim.q(self.arm)

    def tool_pose(self) -> FloatArray:
        return self._server.sim.tool_pose(self.arm)

    def home_q(self) -> FloatArray:
        home = self.controller.arm.home_q
        return np.zeros(self.controller.kin.nq) if home is None else home

    def joint_names(self) -> Sequence[str]:
        return self.controller.kin.joint_names

    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        return self.controller.kin.q_min, self.controller.kin.q_max

    def manip_info(self) -> m.ManipInfo:
        return m.ManipInfo(
            manufactur="cospace sim_backend (emulated)",
            type=self.controller.arm.model,
            axisNum=self.controller.kin.nq,
            cmdCycle=max(1, round(self._server.sim.dt * 1000.0)),
            isGripper=True,
        )

    def base_offset(self) -> FloatArray:
        return self.controller.X_WB

    def state_bits(self) -> int:
        ctrl = self.controller
        bits = 0
        if self.servo_on:
            bits |= STATE_SERVO_ON
        if ctrl.busy and not ctrl.paused:
            bits |= STATE_MOVING
        if self.latched:
            bits |= STATE_ALARMED
        if ctrl.outstanding > self._server.queue_limit:
            bits |= STATE_BUFFER_FULL
        return bits

    def alarms(self) -> Sequence[m.Alarm]:
        return self.latched

    def clear_alarms(self) -> None:
        self.latched.clear()

    def servo(self, on: bool) -> list[CommandEnded]:
        ended = []
        if not on and self.controller.outstanding:
            ended = self._ended(self.controller.stop())
        self.servo_on = on
        return ended

    def servo_is_on(self) -> bool:
        return self.servo_on

    def queue_full(self) -> str | None:
        limit = self._server.queue_limit
        if self.controller.outstanding > limit:
            return f"motion queue full ({limit} commands besides the executing one)"
        return None

    def pause(self) -> None:
        self.controller.pause()

    def resume(self) -> None:
        self.controller.resume()

    def stop(self) -> list[CommandEnded]:
        discarded = self.controller.stop()
        log.info("t = %.2f s: %s stop (%d queued discarded)", self.now(), self.arm, len(discarded))
        return self._ended(discarded)

    def _ended(self, failed: Sequence[Failed]) -> list[CommandEnded]:
        return [self._server.command_ended(f.cmd_id, f.t, f.reason) for f in failed]

    def authorize(self, cmd_id: str, limit: float, q_limit: FloatArray, expires: float) -> None:
        self.controller.authorize(cmd_id, limit, expires)

    def submit(self, cmd_id: str, command: cmds.ControllerCommand) -> ProtocolError | None:
        self._server.sim.send(self.arm, command, self.now())
        return None


@dataclass(eq=False)
class _Endpoint:
    """One arm's controller endpoint: its listener, connections, core and backend."""

    arm: str
    host: str
    port: int
    core: EndpointCore = field(repr=False)
    backend: _SimBackend = field(repr=False)
    server: asyncio.Server | None = None
    connections: dict[int, _Connection] = field(default_factory=dict)

    @property
    def controller(self) -> InterruptibleController:
        """The arm's emulated controller."""
        return self.backend.controller

    @property
    def owner(self) -> _Connection | None:
        """The connection of the arm's owner (its application session), if one is open."""
        number = self.core.owner
        return None if number is None else self.connections.get(number)


def next_chunk(sim_t: float, target: float, dt: float) -> float | None:
    """Where the wall-clock loop advances next: up to ``CHUNK_STEPS`` due sampling instants.

    Due instants are counted in steps exactly as :meth:`LockstepSim.advance` counts them
    (``floor(target / dt + 1e-9)``), so a clock that lands a hair before an instant neither
    spins the loop nor skips the instant.  None when no instant is due.  Times in s.
    """
    k_target = math.floor(target / dt + 1e-9)
    k_now = round(sim_t / dt)
    if k_now >= k_target:
        return None
    return min(k_target, k_now + CHUNK_STEPS) * dt


class SimServer:
    """The cell's emulated controllers as MLI endpoints, one TCP listener per arm.

    - ``cell``: the cell; each arm listens at its ``controller`` ``host:port``.
    - ``speed``: sim seconds per wall-clock second (1 = real time; > 0).
    - ``ports``: per-arm port overrides (0 = an ephemeral port; see :attr:`ports` after
      :meth:`start`); an arm without a ``controller`` address needs one.  ``host`` overrides
      every arm's host.
    - ``q_start``: per-arm start configurations (rad); default the cell's ``home_q`` (zeros
      if none).
    - ``queue_limit``: commands a controller holds besides the executing one; one more is
      ``FULL_MOTION_QUEUE_ERR``.
    - ``feedback_delay_s``: overrides ``timing.feedback_delay_s`` (sim s).
    - ``deviations``: per-arm controller faults that leave the modelled path
      (:class:`~cospace.sim_backend.controller.PathDeviation`).

    ``await start()`` binds and starts the clock; ``await stop()`` closes everything and
    returns :meth:`summary`.  ``done`` is set when the server has stopped (or its simulation
    loop failed: :attr:`error`).
    """

    def __init__(
        self,
        cell: CellConfig,
        speed: float = 1.0,
        ports: Mapping[str, int] | None = None,
        q_start: Mapping[str, FloatArray] | None = None,
        *,
        host: str | None = None,
        queue_limit: int = MOTION_QUEUE_LIMIT,
        feedback_delay_s: float | None = None,
        deviations: Mapping[str, PathDeviation] | None = None,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0.0):
            raise ValueError(f"speed must be a positive number (got {speed})")
        ports = dict(ports or {})
        names = [a.name for a in cell.arms]
        unknown = set(ports) - set(names)
        if unknown:
            raise ValueError(f"ports names unknown arms: {', '.join(sorted(unknown))}")
        self.cell = cell
        self.speed = float(speed)
        self.queue_limit = queue_limit
        self.sim = RealtimeSim(
            cell,
            {k: np.asarray(v, dtype=np.float64) for k, v in (q_start or {}).items()},
            feedback_delay_s=feedback_delay_s,
            queue_limit=queue_limit,
            deviations=dict(deviations or {}),
        )
        self.endpoints: dict[str, _Endpoint] = {}
        self._cmd_numbers = itertools.count(1)
        names_t = tuple(names)
        for a in cell.arms:
            a_host, a_port = "127.0.0.1", None
            if a.controller is not None:
                a_host, _, port_text = a.controller.rpartition(":")
                a_port = int(port_text)
            if a.name in ports:
                a_port = ports[a.name]
            if a_port is None:
                raise ValueError(f"arm {a.name!r} has no controller address; pass ports=")
            backend = _SimBackend(self, a.name, self.sim.arm_controllers[a.name])
            core = EndpointCore(
                a.name,
                backend,
                server_name=SERVER_NAME,
                arms=names_t,
                next_command_id=self._next_command_id,
                who="the simulator",
                authorities=True,  # InterruptibleController.authorize
            )
            self.endpoints[a.name] = _Endpoint(
                a.name, host or a_host.strip("[]") or "127.0.0.1", a_port, core, backend
            )
        self.done = asyncio.Event()
        self.error: BaseException | None = None
        """The exception that ended the simulation loop, if one did."""
        self._loop_task: asyncio.Task[None] | None = None
        self._handlers: set[asyncio.Task[None]] = set()
        self._wall0 = 0.0
        self._wall_end: float | None = None
        self._started = False
        self._stopping = False
        self._summary: dict[str, Any] | None = None

    def _next_command_id(self) -> str:
        """Controller command ids, unique over the cell's arms (``c1``, ``c2``, ...)."""
        return f"c{next(self._cmd_numbers)}"

    # --- lifecycle --------------------------------------------------------------------------

    @property
    def ports(self) -> dict[str, int]:
        """Arm -> the TCP port its endpoint listens on (bound ports after :meth:`start`)."""
        return {name: ep.port for name, ep in self.endpoints.items()}

    @property
    def sim_time(self) -> float:
        """Sim time (s) of the last simulated sampling instant (0 before the first)."""
        return max(self.sim.t, 0.0)

    @property
    def clock(self) -> float:
        """The controllers' clock (s): the sim time the simulation is due at, ``speed`` times
        the wall time since the start, and never behind :attr:`sim_time`.

        Replies are stamped with it.  The physics (``sim_time``, the reports' clock) runs behind
        it when the host is loaded and catches up in bursts; stamped with ``sim_time``, a reply
        would make the planner's round trips follow that jitter and see a clock mismatch.  A
        report measured at ``sim_time`` is never later than this clock, so the offset measured
        from it bounds each report's age from above (the safe side)."""
        if not self._started:
            return self.sim_time
        wall = self._wall_end if self._wall_end is not None else time.monotonic()
        return max(self.speed * (wall - self._wall0), self.sim_time)

    async def start(self) -> None:
        """Bind every arm's listener, simulate instant 0 and start the clock."""
        if self._started:
            raise RuntimeError("SimServer.start() called twice")
        self._started = True
        try:
            for ep in self.endpoints.values():
                ep.server = await asyncio.start_server(
                    partial(self._serve, ep), ep.host, ep.port, reuse_address=True
                )
                ep.port = int(ep.server.sockets[0].getsockname()[1])
                log.info("%s: controller endpoint on %s:%d", ep.arm, ep.host, ep.port)
        except OSError:
            for ep in self.endpoints.values():
                if ep.server is not None:
                    ep.server.close()
            raise
        self._wall0 = time.monotonic()
        self._dispatch(self.sim.advance(0.0))
        self._loop_task = asyncio.create_task(self._run(), name="cospace-sim-loop")
        log.info(
            "simulating cell %r (%s) at %g x real time",
            self.cell.name,
            ", ".join(self.endpoints),
            self.speed,
        )

    async def stop(self) -> dict[str, Any]:
        """Stop: close the listeners and every session, stop the clock; the :meth:`summary`.

        Idempotent: later calls return the same summary.
        """
        if self._summary is not None:
            return self._summary
        self._stopping = True
        for ep in self.endpoints.values():
            ep.core.stopping = True
            if ep.server is not None:
                ep.server.close()
        if self._loop_task is not None:
            self._loop_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._loop_task
        self._wall_end = time.monotonic()
        for ep in self.endpoints.values():
            for conn in list(ep.connections.values()):
                self._close(conn)
        if self._handlers:
            _, pending = await asyncio.wait(set(self._handlers), timeout=CLOSE_TIMEOUT_S)
            for task in pending:
                task.cancel()
            if pending:
                await asyncio.wait(pending, timeout=CLOSE_TIMEOUT_S)
        for ep in self.endpoints.values():
            if ep.server is not None:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(ep.server.wait_closed(), CLOSE_TIMEOUT_S)
        self._summary = self.summary()
        self.done.set()
        log.info("stopped: %s", self._summary)
        return self._summary

    def summary(self) -> dict[str, Any]:
        """What the run measured, JSON-ready (mm for people, s).

        ``collisions`` (ground-truth episodes), ``min_clearance_mm`` (smallest signed distance
        between two arms, negative = penetration; None if no two arms came within the scene's
        ``distmax``), ``sim_time_s``, ``wall_time_s``, ``commands_done`` (all arms), and per arm
        ``arms[name]``: ``commands_done``, ``commands_failed``, ``q_deg`` (final joint angles).
        """
        stats = self.sim.stats
        end = self._wall_end if self._wall_end is not None else time.monotonic()
        wall = end - self._wall0 if self._started else 0.0
        clearance = stats.min_clearance_m
        arms = {
            name: {
                "commands_done": ep.core.counters.commands_done,
                "commands_failed": ep.core.counters.commands_failed,
                "q_deg": [round(math.degrees(float(v)), 4) for v in self.sim.q(name)],
            }
            for name, ep in self.endpoints.items()
        }
        return {
            "collisions": stats.collisions,
            "min_clearance_mm": round(clearance * 1000.0, 3) if math.isfinite(clearance) else None,
            "min_clearance_pair": list(stats.min_clearance_pair)
            if stats.min_clearance_pair
            else None,
            "max_penetration_mm": round(stats.max_penetration_m * 1000.0, 3),
            "collision_steps": stats.collision_steps,
            "sim_time_s": round(self.sim_time, 6),
            "wall_time_s": round(wall, 6),
            "speed": self.speed,
            "commands_done": sum(ep.core.counters.commands_done for ep in self.endpoints.values()),
            "arms": arms,
        }

    # --- the clock --------------------------------------------------------------------------

    async def _run(self) -> None:
        dt = self.sim.dt
        try:
            while True:
                # the same clock as :attr:`clock` (not uvloop's coarse cached loop time, which may
                # read up to a millisecond ahead of it): the physics never runs ahead of the
                # clock replies are stamped with, so no report looks measured after its time
                target = self.speed * (time.monotonic() - self._wall0)
                # Count due sampling instants exactly as LockstepSim.advance does (in steps, not
                # seconds), so a clock landing just before an instant cannot spin this loop.
                while (until := next_chunk(self.sim.t, target, dt)) is not None:
                    before = self.sim.t
                    self._advance(until)
                    if self.sim.t <= before:  # no progress: never spin
                        break
                    await asyncio.sleep(0)
                await asyncio.sleep(LOOP_PERIOD_S)
        except asyncio.CancelledError:
            raise
        except Exception as err:  # a simulator bug: report it, do not hang silently
            log.exception("simulation loop failed")
            self.error = err
            self.done.set()

    def _advance(self, until: float) -> None:
        before = self.sim.in_contact
        events = self.sim.advance(until)
        self._dispatch(events)
        after = self.sim.in_contact
        for a, b in sorted(before - after):
            self._fault(self.sim_time, a, b, f"{a} and {b} no longer touch", active=False)

    def _dispatch(self, events: list[SimEvent]) -> None:
        for ev in events:
            match ev:
                case Feedback():
                    ep = self.endpoints[ev.arm]
                    seq = self._measurement_index(ev.t_measured)
                    self._carry_out(ep, ep.core.feedback(float(ev.t_measured), seq, ev.q))
                case Done():
                    self._finished(ev.arm, ev.cmd_id, ev.t, None)
                case Failed():
                    self._finished(ev.arm, ev.cmd_id, ev.t, ev.reason)
                case CollisionEvent():
                    reason = (
                        f"{ev.arm_a} and {ev.arm_b} touch ({ev.arm_a}:{ev.geom_a} - "
                        f"{ev.arm_b}:{ev.geom_b}, {ev.depth * 1000.0:.1f} mm deep)"
                    )
                    log.warning("t = %.2f s: collision: %s", ev.t, reason)
                    alarm = m.Alarm(
                        code=COLLISION_ALARM, type="FAULT", description=reason[:MAX_TEXT]
                    )
                    for arm in (ev.arm_a, ev.arm_b):
                        latched = self.endpoints[arm].backend.latched
                        if len(latched) < MAX_ITEMS:
                            latched.append(alarm)
                    self._fault(ev.t, ev.arm_a, ev.arm_b, reason, active=True)
                case Started():
                    log.debug("t = %.2f s: %s started %s", ev.t, ev.arm, ev.cmd_id)

    def _measurement_index(self, t: float) -> int:
        """Index (``seq``) of the feedback measurement taken at sim time ``t`` (s)."""
        return round(t / self.cell.timing.feedback_period_s)

    def _last_measured_before(self, t: float) -> int | None:
        """``seq`` of the last measurement strictly before ``t`` (s): a controller event at a
        measurement instant comes before that instant's measurement.  None before the first."""
        period = self.cell.timing.feedback_period_s
        j = math.ceil(t / period - 1e-6) - 1
        return j if j >= 0 else None

    def command_ended(self, cmd_id: str, t: float, reason: str | None) -> CommandEnded:
        """Controller command ``cmd_id`` ended at sim time ``t`` (s): done (``reason`` None) or
        failed, as the endpoint reports it."""
        rc = ReturnId.NG
        if reason is not None and reason.startswith("motion queue full"):
            rc = ReturnId.FULL_MOTION_QUEUE_ERR
        return CommandEnded(cmd_id, t, reason, rc, self._last_measured_before(t))

    def _finished(self, arm: str, cmd_id: str, t: float, reason: str | None) -> None:
        """Command ``cmd_id`` of ``arm`` ended at ``t`` (s): done (``reason`` None) or failed."""
        ep = self.endpoints[arm]
        self._carry_out(ep, ep.core.command_ended(self.command_ended(cmd_id, t, reason)))

    def pendant_stop(self, arm: str) -> None:
        """An operator stops ``arm`` at its controller (the pendant's stop key), not through
        the MLI: the arm brakes by its true stop data; its queued commands end failed at once
        and the executing one when the arm is at rest (``stopped``), reported to the peers as any
        controller-side end is."""
        ep = self.endpoints[arm]
        for ended in ep.backend.stop():
            self._carry_out(ep, ep.core.command_ended(ended))

    def _fault(self, t: float, arm_a: str, arm_b: str, reason: str, *, active: bool) -> None:
        """Push a ``collision`` fault about ``arm_a`` / ``arm_b`` to every peer of every arm."""
        for name, ep in self.endpoints.items():
            arm = name if name in (arm_a, arm_b) else arm_a
            self._carry_out(ep, ep.core.fault(t, "collision", reason, arm=arm, active=active))

    # --- connections (the shell: bytes in, the core's outputs out) ---------------------------

    async def _serve(
        self, ep: _Endpoint, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._handlers.add(task)
        peername = writer.get_extra_info("peername")
        peer = f"{peername[0]}:{peername[1]}" if isinstance(peername, tuple) else str(peername)
        conn = _Connection(ep.core.connect(peer), writer)
        ep.connections[conn.number] = conn
        try:
            while not conn.closed:
                data = await reader.read(READ_CHUNK)
                if not data:
                    break
                self._carry_out(ep, ep.core.receive_data(conn.number, data))
        except (ConnectionError, OSError) as err:
            log.info("%s: session %d: %s", ep.arm, conn.number, err)
        finally:
            self._close(conn)
            ep.connections.pop(conn.number, None)
            ep.core.disconnect(conn.number)
            with contextlib.suppress(Exception):
                await writer.wait_closed()
            if task is not None:
                self._handlers.discard(task)

    def _carry_out(self, ep: _Endpoint, outputs: list[EndpointOutput]) -> None:
        for out in outputs:
            conn = ep.connections.get(out.session)
            if conn is None:
                continue
            match out:
                case Send():
                    self._write(ep, conn, out.data)
                case CloseSession():
                    self._close(conn)

    def _write(self, ep: _Endpoint, conn: _Connection, data: bytes) -> None:
        if conn.closed:
            return
        try:
            conn.writer.write(data)
        except (ConnectionError, OSError, RuntimeError):
            self._close(conn)
            return
        if conn.writer.transport.get_write_buffer_size() > MAX_WRITE_BUFFER:
            log.warning("%s: session %d reads too slowly: closed", ep.arm, conn.number)
            self._close(conn)

    @staticmethod
    def _close(conn: _Connection) -> None:
        if conn.closed:
            return
        conn.closed = True
        with contextlib.suppress(Exception):
            conn.writer.close()


__all__ = [
    "DEFAULT_START_SEEDS",
    "STOPPED_REASON",
    "SimServer",
    "solve_start_q",
]
