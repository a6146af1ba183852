"""The guarded method's fault rows of ``cospace verify faults`` (``--method guarded``).

Each row runs the matrix's random scenarios under one fault of what the guarded basis relies on
(``docs/design.md`` "What each basis relies on"): the controller's hold, the link, the planner's
cadence, the feedback and the other arms.  Faults that act "while entering" are injected at the
first instant some arm moves under a partial movement authority (the *onset*; a run in which no
arm ever does is counted as not triggered, and still checked):

- ``hold ×1``: every hold is honoured at the declared hold latency (the emulator's true stop data
  equal to the declared data, the cell's default) — the basis at its bound;
- ``hold ×2``: the controller takes twice the declared hold latency (measured, not judged: a
  controller slower than its declaration breaks the basis, and the ground truth must say so);
- ``hold ignored``: every controller ignores ``pause`` (measured, not judged: the authority
  alone must keep the arm short of its limit);
- ``link cut``: for :data:`CUT_S` from the onset the entering arm's reports are lost and no order
  reaches its controller (authorities, holds and resumes lost; releases and stops late);
- ``stall at expiry − ε`` / ``+ ε``: the planner does not run from the onset until ε before
  (after) the entering arm's authority expires (ε = :data:`STALL_EPS_S`): its renewal comes
  just in time, or the controller latches a hold on expiry;
- ``report burst``: every arm's reports are lost for :data:`BURST_S` from the onset;
- ``leaving arm stops dead``: at the onset every other moving arm brakes to rest and never goes
  on (:meth:`~cospace.sim_backend.realtime.InterruptibleController.halt`);
- ``unauthorised resume``: an arm the planner holds, once at rest, is resumed at its controller
  (a pendant, an external start); timed from its first motion after that (it may stand at its
  authority limit until the limit is extended).

Per row it adds to the matrix's counts the runs in which the fault was triggered and, from the
ground truth, the time from each onset (for ``hold`` rows: each ``pause`` sent) until the
affected arm stood still; an arm that rightly went on (a stall that ended before expiry) gives
no sample.  A daemon restart while an arm is held needs the daemon and its journal and is a row
of ``cospace verify tcp`` (``docs/design.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cospace.robots.cell import CellConfig
from cospace.server.core.actions import Action, Hold, Stop
from cospace.server.core.methods.guarded import Guarded
from cospace.server.core.planner import Planner
from cospace.sim_backend.lockstep import LockstepSim
from cospace.sim_backend.realtime import RealtimeSim

FloatArray = npt.NDArray[np.float64]

CUT_S = 2.0
"""How long the link cut lasts (s): past the authority's life (1 s), so the controller's own
expiry is what holds the arm."""
BURST_S = 0.5
"""How long the report burst lasts (s): 50 reports of every arm."""
STALL_EPS_S = 0.05
"""ε (s) of the stall rows: five ticks either side of the authority's expiry."""
REST_EPS_RAD = 1e-7
"""A true joint change per step (rad, max-norm) below which an arm counts as standing still."""
DEAD_GRACE_S = 5.0
"""``dead``: how long (s) after the hold's limit (``timing.deadlock_fail_s``) the run goes on."""
RESUME_AFTER_S = 0.2
"""How long (s) a held arm has stood still before the unauthorised resume."""

GUARD_KINDS = (
    "hold",
    "ignore",
    "cut",
    "stall-",
    "stall+",
    "burst",
    "dead",
    "resume",
)


@dataclass(frozen=True)
class GuardFault:
    """One guarded fault: ``kind`` (one of :data:`GUARD_KINDS`) and, for ``hold``, the true hold
    latency as a multiple of the declared one."""

    kind: str
    latency_factor: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in GUARD_KINDS:
            raise ValueError(f"kind: {self.kind!r} is not one of {', '.join(GUARD_KINDS)}")

    @property
    def judged(self) -> bool:
        """False for the faults outside the basis (a slower hold, an ignored one): measured
        and reported, not held to the promises."""
        return not (self.kind == "ignore" or (self.kind == "hold" and self.latency_factor > 1.0))

    @property
    def entering(self) -> bool:
        """True for faults injected at the onset of a guarded entry."""
        return self.kind in ("cut", "stall-", "stall+", "burst", "dead")


def emulated_config(config: CellConfig, fault: GuardFault) -> CellConfig:
    """``config`` with each arm's emulated (true) stop data as ``fault`` needs it: the hold
    latency ``latency_factor`` times the declared one (the planner keeps the declared data)."""
    if fault.kind != "hold" or fault.latency_factor == 1.0:
        return config
    arms = []
    for arm in config.arms:
        base = arm.emulated_stop or arm.stop
        if base is None:
            arms.append(arm)
            continue
        declared = arm.stop.hold_latency_s if arm.stop is not None else base.hold_latency_s
        true = base.model_copy(update={"hold_latency_s": fault.latency_factor * declared})
        arms.append(arm.model_copy(update={"emulated_stop": true}))
    return config.model_copy(update={"arms": arms})


@dataclass
class GuardFaultRun:
    """One run's injection and ground-truth timing: ``run_programs``' ``link``, ``on_step``
    and (through :meth:`saw`) ``on_action``."""

    fault: GuardFault
    method: Guarded
    onset: float | None = None
    """When the fault was injected (s; None: not triggered)."""
    entering: str = ""
    """The arm under a partial authority at the onset."""
    window: tuple[float, float] = (0.0, 0.0)
    """The cut, stall or burst (s, half-open)."""
    samples: list[float] = field(default_factory=list)
    """Per onset, the time (s) until the affected arm stood still, held (by the planner, its
    authority or its expiry) or stopped by the planner."""
    went_on: int = 0
    """Onsets after which the affected arm ended its motion without being held."""
    end_at: float | None = None
    """``dead``: when the run ends (s): the entering arm's hold has long turned into a stop by
    then, and the halted arm's motion never ends (its commands stay held by the planner's
    fault, not lost)."""
    _watch: dict[str, float] = field(default_factory=dict)
    """Arms whose coming to rest is being timed -> their onset (s)."""
    _motion: dict[str, str | None] = field(default_factory=dict)
    """Watched arms -> the command they were executing at the onset."""
    _last_q: dict[str, FloatArray] = field(default_factory=dict)
    _held_at: dict[str, float] = field(default_factory=dict)
    """Arms the planner holds -> since when they stand still (s; inf: still moving)."""
    _holds: list[tuple[str, float]] = field(default_factory=list)
    """Holds sent (arm, s) not yet looked at: timed if the arm was moving."""
    _resumed: bool = False
    moved_at: float | None = None
    """``resume``: when the arm resumed at its controller first moved (s); it may stand at its
    authority limit until the limit is extended."""
    stops: list[tuple[str, float]] = field(default_factory=list)
    """The planner's stops (arm, s) after the onset."""

    # ---------------------------------------------------------------- LinkFaults
    def drops_report(self, arm: str, now: float) -> bool:
        if not self._in_window(now):
            return False
        return self.fault.kind == "burst" or (self.fault.kind == "cut" and arm == self.entering)

    def cuts_orders(self, arm: str, now: float) -> bool:
        return self.fault.kind == "cut" and arm == self.entering and self._in_window(now)

    def planner_stalled(self, now: float) -> bool:
        return self.fault.kind in ("stall-", "stall+") and self._in_window(now)

    def _in_window(self, now: float) -> bool:
        return self.onset is not None and self.window[0] <= now < self.window[1]

    # ---------------------------------------------------------------- on_action
    def saw(self, act: Action, now: float) -> None:
        """A planner action: holds start the timing of ``hold`` / ``ignore`` rows (and arm
        the unauthorised resume); stops are recorded."""
        if isinstance(act, Hold):
            if self.fault.kind in ("hold", "ignore"):
                self._holds.append((act.arm, now))
            self._held_at.setdefault(act.arm, float("inf"))
        elif isinstance(act, Stop) and self.onset is not None:
            self.stops.append((act.arm, now))

    # ---------------------------------------------------------------- on_step
    def __call__(self, now: float, sim: LockstepSim, planner: Planner) -> bool:
        assert isinstance(sim, RealtimeSim), "the guarded rows need the interruptible emulator"
        if self.fault.kind == "ignore":
            for ctrl in sim.arm_controllers.values():
                if "pause" not in vars(ctrl):
                    ctrl.pause = _ignored  # type: ignore[method-assign]
        for arm, at in self._holds:
            if self._moving(arm, sim) and arm not in self._watch:
                self._watch[arm] = at
                if self.onset is None:
                    self.onset, self.entering = at, arm
        self._holds.clear()
        if self.onset is None and self.fault.entering:
            self._trigger(now, sim, planner)
        if self.fault.kind == "resume":
            self._resume(now, sim)
        self._time_rest(now, sim)
        return self.end_at is not None and now >= self.end_at

    def _trigger(self, now: float, sim: RealtimeSim, planner: Planner) -> None:
        for rec in planner.arms:
            auth = self.method.authority_of(rec.index)
            if auth is None or auth.complete or rec.state != "BUSY":
                continue
            ctrl = sim.arm_controllers[rec.name]
            if ctrl.paused or not self._moving(rec.name, sim):
                continue
            leaving = [o.name for o in planner.arms if o.name != rec.name]
            leaving = [n for n in leaving if self._moving(n, sim)]
            if self.fault.kind == "dead" and not leaving:
                continue  # no arm on its way out to stop dead yet
            self.onset, self.entering = now, rec.name
            kind = self.fault.kind
            if kind == "cut":
                self.window = (now, now + CUT_S)
            elif kind == "burst":
                self.window = (now, now + BURST_S)
            elif kind in ("stall-", "stall+"):
                eps = STALL_EPS_S if kind == "stall+" else -STALL_EPS_S
                self.window = (now, max(auth.expires + eps, now))
            elif kind == "dead":
                self.end_at = now + planner.cell.config.timing.deadlock_fail_s + DEAD_GRACE_S
                for name in leaving:
                    sim.arm_controllers[name].halt()
            self._watch[rec.name] = now
            return

    def _resume(self, now: float, sim: RealtimeSim) -> None:
        if self._resumed:
            if self.moved_at is None and self._moving(self.entering, sim):
                self.moved_at = now  # timed from here: its first motion while held
                self._watch[self.entering] = now
            return
        for arm, since in list(self._held_at.items()):
            ctrl = sim.arm_controllers[arm]
            if not ctrl.paused:
                self._held_at.pop(arm)
                continue
            if not self._still(arm, sim):
                self._held_at[arm] = float("inf")
            elif since == float("inf"):
                self._held_at[arm] = now
            elif now - since >= RESUME_AFTER_S and ctrl.hold_reasons == {"pause"}:
                ctrl.resume()  # not the planner's: a pendant
                self._resumed = True
                self.onset, self.entering = now, arm
                return

    def _moving(self, arm: str, sim: RealtimeSim) -> bool:
        return not self._still(arm, sim)

    def _still(self, arm: str, sim: RealtimeSim) -> bool:
        last = self._last_q.get(arm)
        return last is not None and float(np.max(np.abs(sim.q(arm) - last))) < REST_EPS_RAD

    def _time_rest(self, now: float, sim: RealtimeSim) -> None:
        for arm, since in list(self._watch.items()):
            ctrl = sim.arm_controllers[arm]
            cmd = ctrl.current_command
            if arm not in self._motion:
                self._motion[arm] = None if cmd is None else cmd.id
            if now <= since:
                continue
            same = cmd is not None and cmd.id == self._motion[arm]
            stopped = any(a == arm for a, _ in self.stops)
            if same and not (self._still(arm, sim) and ctrl.paused):
                continue  # still on its way, or held and not yet at rest
            self._watch.pop(arm)
            self._motion.pop(arm)
            if same or stopped:
                self.samples.append(now - since)
            else:
                self.went_on += 1  # it ended its motion unheld: nothing to time
        for arm in sim.arm_controllers:
            self._last_q[arm] = sim.q(arm).copy()


def _ignored() -> None:
    """A controller's ``pause`` that does nothing (the ``hold ignored`` fault)."""


__all__ = [
    "BURST_S",
    "CUT_S",
    "GUARD_KINDS",
    "STALL_EPS_S",
    "GuardFault",
    "GuardFaultRun",
    "emulated_config",
]
