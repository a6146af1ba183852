"""Declared stopping behaviour of one arm, in the form safety data sheets give it.

ISO 10218-1 (Annex B) has robot makers state, for a category-1 or -2 stop, the *stopping time*
and *stopping distance* at several speeds (and loads and extensions); a controller reached over a
network adds a *hold latency* before it starts to brake.  A cell file declares them per arm
(``[arms.stop]``) as a table against the arm's speed, as a fraction of its upper speed bound
(``timing.max_speed_mm_s`` for tool-line moves, the model's joint speed limits for joint
moves).  A table, not one deceleration: a controller whose stop ramp takes a constant time
travels, at 20 % speed, five times what a constant deceleration predicts.

Between and below the table's points the stopping time and distance are interpolated
piecewise linearly; below the first point the time is that point's and the distance falls
linearly to 0 at rest.  For a distance that is convex in the speed (constant deceleration:
``v^2 / 2a``; constant time: linear) these interpolations never under-estimate it.

People type the file: times in s, distances in mm (tool path, ``path_model = "linear"``) or in
degrees (joint-space path length, ``path_model = "joint"``); :meth:`StopData.distance` returns
SI (m or rad).  Nothing here is invented for a real controller: the numbers come from its data
sheet or are measured (``docs/design.md``, "Stopping data").
"""

from __future__ import annotations

import itertools
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from cospace.robots.frames import DEG, MM


class StopData(BaseModel):
    """Stopping time and distance of one arm against its speed, and its hold latency.

    ``speed_fraction`` is increasing and ends at 1.0 (full speed); ``stop_time_s`` and
    ``stop_distance_mm`` (or ``stop_distance_deg``) have one entry per speed, the distance
    non-decreasing.  ``path_margin_mm`` bounds how far the arm may leave its modelled path
    while braking (at any link sphere).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    hold_latency_s: Annotated[float, Field(ge=0.0, le=5.0)]
    """Worst time (s) from the planner sending a hold until the arm starts to brake: the link
    plus the controller's reaction."""
    speed_fraction: Annotated[list[Annotated[float, Field(gt=0.0, le=1.0)]], Field(min_length=1)]
    stop_time_s: list[Annotated[float, Field(ge=0.0, le=60.0)]]
    """Time (s) from the start of braking to rest, at each ``speed_fraction``."""
    stop_distance_mm: list[Annotated[float, Field(ge=0.0)]] | None = None
    """Tool-path distance (mm) covered while braking (arms with ``path_model = "linear"``)."""
    stop_distance_deg: list[Annotated[float, Field(ge=0.0)]] | None = None
    """Joint-space path length (degrees) covered while braking (``path_model = "joint"``)."""
    path_margin_mm: Annotated[float, Field(ge=0.0, le=100.0)] = 0.0

    @model_validator(mode="after")
    def _consistent(self) -> StopData:
        n = len(self.speed_fraction)
        if any(b <= a for a, b in itertools.pairwise(self.speed_fraction)):
            raise ValueError("speed_fraction must be strictly increasing")
        if self.speed_fraction[-1] != 1.0:
            raise ValueError("speed_fraction must end at 1.0 (full speed)")
        if len(self.stop_time_s) != n:
            raise ValueError(f"stop_time_s needs {n} entries, one per speed_fraction")
        given = [d for d in (self.stop_distance_mm, self.stop_distance_deg) if d is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of stop_distance_mm (linear) or stop_distance_deg")
        dist = given[0]
        name = "stop_distance_mm" if self.stop_distance_mm is not None else "stop_distance_deg"
        if len(dist) != n:
            raise ValueError(f"{name} needs {n} entries, one per speed_fraction")
        if any(b < a for a, b in itertools.pairwise(dist)):
            raise ValueError(f"{name} must not decrease with speed")
        return self

    @property
    def distance_unit(self) -> str:
        """``"mm"`` (tool path) or ``"deg"`` (joint-space path) as declared."""
        return "mm" if self.stop_distance_mm is not None else "deg"

    def time(self, fraction: float) -> float:
        """Stopping time (s) from ``fraction`` of full speed (clipped to [0, 1])."""
        f = min(max(fraction, 0.0), 1.0)
        return float(np.interp(f, self.speed_fraction, self.stop_time_s))

    def distance(self, fraction: float) -> float:
        """Stopping distance from ``fraction`` of full speed, in m (tool path) or rad
        (joint-space path): see :attr:`distance_unit`."""
        f = min(max(fraction, 0.0), 1.0)
        table = self.stop_distance_mm
        if table is None:
            table = self.stop_distance_deg
        assert table is not None
        scale = MM if self.stop_distance_mm is not None else DEG
        xs = [0.0, *self.speed_fraction]
        ys = [0.0, *table]
        return float(np.interp(f, xs, ys)) * scale


def ramp_only(
    hold_latency_s: float, stop_time_s: float, linear: bool, full_speed: float
) -> StopData:
    """Stop data of a controller that starts braking after ``hold_latency_s`` and whose speed
    falls linearly to zero in ``stop_time_s`` from any speed (so it covers
    ``v * stop_time_s / 2``).  ``full_speed`` in mm/s (``linear``) or deg/s (joint paths)."""
    d = 0.5 * full_speed * stop_time_s
    if linear:
        return StopData(
            hold_latency_s=hold_latency_s,
            speed_fraction=[1.0],
            stop_time_s=[stop_time_s],
            stop_distance_mm=[d],
        )
    return StopData(
        hold_latency_s=hold_latency_s,
        speed_fraction=[1.0],
        stop_time_s=[stop_time_s],
        stop_distance_deg=[d],
    )
