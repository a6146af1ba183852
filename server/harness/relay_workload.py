"""A workload designed to make the guard hold *moving* arms: the relay.

Table 3 under ``guarded`` makes the guard send only pauses written with a motion's release (the
arm not yet moving), so it says nothing about the daemon's time from a controller's report (or a
tick) to the ``pause`` written for a moving arm.  In the relay the two arms of the paper's cell
take turns at a spot in the middle of the common workspace:

- arm2 goes to its spot pose and flags ``S<k>``, dwells there (0.3 s: its work), leaves *up and
  back* towards its own side, then returns to its waiting pose beside the common workspace;
- arm1 waits for that flag, then moves along the line through the spot from its own side to
  its spot pose, 20 mm from arm2's: ``guarded`` releases it while arm2 is still leaving, with the
  first stretch of its path free, so it sets off; the rest stays held by arm2's arm until arm2 has
  risen clear, which it cannot outrun, so the guard holds it on its way (or at its release, when
  its limit is already within the stop envelope) and resumes it once arm2 has freed the space;
  then the roles swap (arm2 waits for arm1's ``S<k>``).

In lockstep (the same commands as a scenario file: :func:`relay_scenario_toml`, ``cospace bench
run``) three turns per arm give 10 holds, 5 of them of a moving arm.  Poses: mm and degrees in W,
tool down (people type them): the spot poses (350, ∓10, 220), the way out to (350, ∓150, 330),
the waiting poses (350, ∓200, 220) (arm1 at y < 0, arm2 at y > 0).
"""

from __future__ import annotations

from cospace.clients.apps.common import PoseMmDeg, Step, TaskPlan, down, move

SPOT_Y_MM = 10.0
"""|y| (mm) of each arm's spot pose, either side of the middle."""
Z_MM = 220.0
"""Height (mm) of the spot and waiting poses."""
UP_MM = (150.0, 330.0)
"""|y| and z (mm) of the pose an arm leaves the spot to: up and back towards its side."""
SIDE_Y_MM = 200.0
"""|y| (mm) of each arm's waiting pose on its own side, on the line through the spot."""
WORK_S = 0.3
"""How long (s) an arm dwells at the spot before it leaves."""
TURNS = 6
"""Turns at the spot per arm (default)."""
FIRST = "arm2"
"""The arm that takes the spot first."""


def _sign(arm: str) -> float:
    return -1.0 if arm == "arm1" else 1.0


def side(arm: str) -> PoseMmDeg:
    """``arm``'s waiting pose on its own side (mm): arm1 at y < 0, arm2 at y > 0."""
    return down(350.0, _sign(arm) * SIDE_Y_MM, Z_MM)


def spot(arm: str) -> PoseMmDeg:
    """``arm``'s pose at the spot (mm)."""
    return down(350.0, _sign(arm) * SPOT_Y_MM, Z_MM)


def way_out(arm: str) -> PoseMmDeg:
    """Where ``arm`` leaves the spot to (mm): up and back towards its own side."""
    return down(350.0, _sign(arm) * UP_MM[0], UP_MM[1])


def relay_plans(arm: str, turns: int = TURNS) -> list[TaskPlan]:
    """``arm``'s program as tasks (:func:`~cospace.clients.apps.common.run_plan`): to its side;
    then per turn ``S<k>`` (to its spot pose, after the other arm's previous turn at it) and
    ``L<k>`` (dwell, up and back, to its waiting pose)."""
    if arm not in ("arm1", "arm2"):
        raise ValueError(f"arm: the relay runs on the paper cell's arm1 and arm2, not {arm!r}")
    other = "arm1" if arm == "arm2" else "arm2"
    plans = [TaskPlan("start", (move(side(arm), "side"),))]
    for k in range(1, turns + 1):
        prior = k - 1 if arm == FIRST else k
        after = ((other, f"S{prior}"),) if prior >= 1 else ()
        plans.append(TaskPlan(f"S{k}", (move(spot(arm), f"spot {k}"),), after))
        leave = (Step("dwell", seconds=WORK_S), move(way_out(arm), f"leave {k}"))
        plans.append(TaskPlan(f"L{k}", (*leave, move(side(arm), f"wait {k}"))))
    return plans


def relay_scenario_toml(turns: int = TURNS) -> str:
    """The same programs as a scenario file for ``cospace bench run`` (lockstep)."""

    def pose(p: PoseMmDeg) -> str:
        return "[" + ", ".join(f"{v:.1f}" for v in p) + "]"

    lines = [
        'name = "relay"',
        'description = "designed: each arm enters the middle right behind the other leaving it"',
        'cell = "paper"',
        "priority = true",
        "",
    ]
    for arm in ("arm1", "arm2"):
        lines += [f"[arms.{arm}]", "commands = ["]
        for plan in relay_plans(arm, turns):
            after = ", ".join(f'"{a}:{t}"' for a, t in plan.after)
            for i, step in enumerate(plan.steps):
                extra = f", after = [{after}]" if after and i == 0 else ""
                if step.kind == "move":
                    assert step.pose is not None
                    lines.append(
                        f'  {{ move = {pose(step.pose)}, label = "{step.label}"{extra} }},'
                    )
                else:
                    lines.append(f"  {{ dwell_s = {step.seconds}{extra} }},")
            if plan.name != "start":
                lines.append(f'  {{ task_end = "{plan.name}" }},')
        lines += ["]", ""]
    return "\n".join(lines)


__all__ = [
    "FIRST",
    "SIDE_Y_MM",
    "SPOT_Y_MM",
    "TURNS",
    "WORK_S",
    "relay_plans",
    "relay_scenario_toml",
    "side",
]
