"""A workload designed to make the guard hold *moving* arms: the relay.

Table 3 under ``guarded`` at 1× real time makes the guard send only pauses written with a
motion's release (the arm not yet moving), so it says nothing about the daemon's time from a
controller's report (or a tick) to the ``pause`` written for a moving arm.  In the relay the two
arms of the paper's cell take turns at one spot in the middle of the common workspace:

- arm2 goes to the spot and flags ``S<k>``, dwells there (0.3 s: its work) and leaves straight back
  to its own side along +y;
- arm1 waits for that flag, then moves to the spot along the same line from its own side:
  ``guarded`` releases it while arm2 is still leaving, right behind it, so the guard holds it
  as its stop envelope meets the space arm2 has not yet freed, and resumes it as arm2 frees
  more; then the roles swap (arm2 waits for arm1's ``S<k>``).

In lockstep (the same commands as a scenario file: :func:`relay_scenario_toml`, ``cospace bench
run``) ``guarded`` holds almost every entry: 11 holds in 12 entries with six turns each.  Poses:
mm and degrees in W, tool down (people type them); the spot (350, 0, 220) mm, the sides at
|y| = 200 mm.
"""

from __future__ import annotations

from cospace.clients.apps.common import PoseMmDeg, Step, TaskPlan, down, move

SPOT: PoseMmDeg = down(350.0, 0.0, 220.0)
"""The shared spot in the middle (mm)."""
SIDE_Y_MM = 200.0
"""|y| (mm) of each arm's waiting pose on its own side, on the line through the spot."""
WORK_S = 0.3
"""How long (s) an arm dwells at the spot before it leaves."""
TURNS = 6
"""Turns at the spot per arm (default)."""
FIRST = "arm2"
"""The arm that takes the spot first."""


def side(arm: str) -> PoseMmDeg:
    """``arm``'s waiting pose on its own side (mm): arm1 at y < 0, arm2 at y > 0."""
    sign = -1.0 if arm == "arm1" else 1.0
    return down(350.0, sign * SIDE_Y_MM, 220.0)


def relay_plans(arm: str, turns: int = TURNS) -> list[TaskPlan]:
    """``arm``'s program as tasks (:func:`~cospace.clients.apps.common.run_plan`): to its side;
    then per turn ``S<k>`` (to the spot, after the other arm's previous turn at it) and
    ``L<k>`` (dwell, back to its side)."""
    if arm not in ("arm1", "arm2"):
        raise ValueError(f"arm: the relay runs on the paper cell's arm1 and arm2, not {arm!r}")
    other = "arm1" if arm == "arm2" else "arm2"
    plans = [TaskPlan("start", (move(side(arm), "side"),))]
    for k in range(1, turns + 1):
        prior = k - 1 if arm == FIRST else k
        after = ((other, f"S{prior}"),) if prior >= 1 else ()
        plans.append(TaskPlan(f"S{k}", (move(SPOT, f"spot {k}"),), after))
        plans.append(
            TaskPlan(f"L{k}", (Step("dwell", seconds=WORK_S), move(side(arm), f"leave {k}")))
        )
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
    "SPOT",
    "TURNS",
    "WORK_S",
    "relay_plans",
    "relay_scenario_toml",
    "side",
]
