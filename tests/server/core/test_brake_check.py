"""The in-time check of a held arm's braking (``server/core/brake_check.py``): an honest brake
along the declared profile (and along gentler or earlier ones) passes at every report; a hold
ignored, late, or an arm starting while held is caught within a few feedback periods of the
moment braking had to begin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cospace.robots.stopping import StopData
from cospace.server.core.brake_check import BrakeCheck, BrakeProfile

V = 0.1  # speed bound, m/s of tool path (the paper cell: 100 mm/s)
LATENCY = 0.1
PERIOD = 0.05
T_HOLD = 1.0  # planner = controller time here
PAPER = StopData(
    hold_latency_s=LATENCY,
    speed_fraction=[0.2, 0.5, 1.0],
    stop_time_s=[1.0, 1.0, 1.0],
    stop_distance_mm=[10.0, 25.0, 50.0],
)


def profile(stop: StopData = PAPER, exact: bool = True) -> BrakeProfile:
    return BrakeProfile(stop, V, exact)


def trajectory(
    v0: float,
    brake_at: float | None,
    *,
    accel: float = 0.0,
    p: float = 1.0,
    stop_time: float = 1.0,
    start: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact positions (m) at the report instants 0, 0.05, ... 3 s of an arm moving at ``v0``
    from ``start`` (accelerating at ``accel`` up to ``V``) that brakes from ``brake_at`` as
    ``v (1 - τ/T)^p`` (``None``: never brakes)."""
    dt = 1e-4
    ts = np.arange(0.0, 3.0 + dt / 2, dt)
    v = np.empty_like(ts)
    cur = v0
    vb = None
    for i, t in enumerate(ts):
        if t < start:
            v[i] = 0.0
            continue
        if brake_at is None or t < brake_at:
            cur = min(cur + accel * dt, V) if accel else cur
            v[i] = cur
        else:
            if vb is None:
                vb = cur
            tau = t - brake_at
            v[i] = vb * max(0.0, 1.0 - tau / stop_time) ** p if tau < stop_time else 0.0
    s = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)))
    report = np.round(np.arange(0.0, 3.0 + 1e-9, PERIOD) / dt).astype(int)
    return ts[report], s[report]


def run(check: BrakeCheck, ts: np.ndarray, s: np.ndarray) -> float | None:
    """Feed the reports (the last three before the hold as the run-up); the controller time of
    the report that gave the verdict, or None."""
    for t, x in zip(ts, s, strict=True):
        if t > T_HOLD - 3 * PERIOD - 1e-9 and check.add(float(t), float(x)) is not None:
            return float(t)
    return None


def new_check(**kw: float) -> BrakeCheck:
    return BrakeCheck(T_HOLD + LATENCY, profile(), **kw)


@pytest.mark.parametrize("v0", [0.02, 0.05, 0.1])
@pytest.mark.parametrize("latency", [LATENCY, 0.05, 0.0, 0.033])
def test_an_honest_brake_is_never_flagged(v0: float, latency: float) -> None:
    ts, s = trajectory(v0, T_HOLD + latency)
    assert run(new_check(), ts, s) is None


@pytest.mark.parametrize("accel", [0.1, 0.05])
def test_an_arm_accelerating_into_the_hold_is_not_flagged(accel: float) -> None:
    for v0 in (0.0, 0.03, 0.06):
        ts, s = trajectory(v0, T_HOLD + LATENCY, accel=accel)
        assert run(new_check(), ts, s) is None, v0


def test_a_motion_starting_within_the_latency_is_not_flagged() -> None:
    for start in (T_HOLD - 0.02, T_HOLD + 0.05, T_HOLD + LATENCY - 0.005):
        ts, s = trajectory(0.0, T_HOLD + LATENCY, accel=0.1, start=start)
        assert run(new_check(), ts, s) is None, start


def test_a_gentler_onset_within_the_evidence_share_passes() -> None:
    # p = 0.7: the speed falls more slowly at first than the declared linear ramp
    ts, s = trajectory(0.1, T_HOLD + LATENCY, p=0.7)
    assert run(new_check(), ts, s) is None


def test_an_ignored_hold_is_caught_two_periods_after_braking_had_to_begin() -> None:
    ts, s = trajectory(0.1, None)
    at = run(new_check(), ts, s)
    assert at is not None and at <= T_HOLD + LATENCY + 2 * PERIOD + 1e-9
    check = new_check()
    run(check, ts, s)
    assert check.verdict is not None and "not braking" in check.verdict


def test_an_ignored_hold_while_accelerating_is_caught_a_period_later() -> None:
    ts, s = trajectory(0.02, None, accel=0.05)  # still accelerating at 1.1 s (0.075 m/s)
    check = new_check()
    at = run(check, ts, s)
    assert at is not None and at <= T_HOLD + LATENCY + 3 * PERIOD + 1e-9
    assert check.verdict is not None and "speeding up" in check.verdict


def test_a_hold_twice_as_late_as_declared_is_caught_before_it_brakes() -> None:
    ts, s = trajectory(0.1, T_HOLD + 2 * LATENCY)
    at = run(new_check(), ts, s)
    assert at is not None and at <= T_HOLD + 2 * LATENCY + 1e-9


def test_an_arm_starting_while_held_is_caught_at_its_first_moving_interval() -> None:
    ts, s = trajectory(0.0, None, accel=0.1, start=T_HOLD + 0.5)
    at = run(new_check(), ts, s)
    assert at is not None and at <= T_HOLD + 0.5 + 2 * PERIOD + 1e-9
    check = new_check()
    run(check, ts, s)
    assert check.verdict is not None and "speeding up" in check.verdict


def test_a_slow_arm_below_the_noise_is_left_to_the_rest_check() -> None:
    # 1 mm/s: the profile's fall over a period is far below the reports' noise
    ts, s = trajectory(0.001, None)
    assert run(new_check(), ts, s) is None


def test_stamp_jitter_widens_the_allowance() -> None:
    rng = np.random.default_rng(4)
    ts, s = trajectory(0.1, T_HOLD + LATENCY)
    jittered = ts + rng.uniform(-0.002, 0.002, ts.shape)
    # without allowing for it, 2 ms stamp errors make an honest brake look wrong somewhere
    flagged = 0
    for seed in range(20):
        r = np.random.default_rng(seed)
        js = ts + r.uniform(-0.002, 0.002, ts.shape)
        if run(new_check(), js, s) is not None:
            flagged += 1
        assert run(new_check(jitter_s=0.002), js, s) is None
    assert flagged > 0
    assert run(new_check(jitter_s=0.002), jittered, s) is None


def test_the_profile_takes_the_slowest_fall_the_declaration_allows() -> None:
    prof = profile()
    assert prof.fall(0.1, 0.05) == pytest.approx(0.1 * 0.05)  # linear ramp over 1 s
    assert prof.fall(0.1, 2.0) == pytest.approx(0.1)
    assert prof.fall(0.0, 0.05) == 0.0
    # constant deceleration (distance v^2 / 2a): p = 1 too, the time scales with speed
    decel = StopData(
        hold_latency_s=0.1,
        speed_fraction=[0.5, 1.0],
        stop_time_s=[0.5, 1.0],
        stop_distance_mm=[12.5, 50.0],
    )
    assert BrakeProfile(decel, V, True).fall(0.05, 0.1) == pytest.approx(0.05 * 0.1 / 0.5)
    # a joint path's speed only bounds its fraction from below: the longest time above it
    slow_top = StopData(
        hold_latency_s=0.1,
        speed_fraction=[0.5, 1.0],
        stop_time_s=[0.5, 2.0],
        stop_distance_deg=[10.0, 60.0],
    )
    exact = BrakeProfile(slow_top, 1.0, True).fall(0.5, 0.1)
    bound = BrakeProfile(slow_top, 1.0, False).fall(0.5, 0.1)
    assert 0.0 <= bound < exact
    # a declaration whose distance is v T (no fall before the end) allows no early verdict
    flat = StopData(
        hold_latency_s=0.1, speed_fraction=[1.0], stop_time_s=[1.0], stop_distance_mm=[100.0]
    )
    assert BrakeProfile(flat, V, True).fall(0.1, 0.5) == 0.0
    assert math.isclose(BrakeProfile(PAPER, V, True).fall(0.1, 0.5), 0.05)
