"""Is a held arm braking the way its declared stop profile says?  Checked in time, report by
report, so a hold that is late or ignored is caught within a few feedback periods of the moment
braking had to begin, not only once the arm should long have been at rest.

The declaration (:class:`~cospace.robots.stopping.StopData`) gives, at each speed, the stop time
``T`` and distance ``D``.  Read as a profile in time (the emulator brakes exactly so,
:mod:`cospace.sim_backend.realtime`), the speed falls from ``v`` as ``v (1 - τ/T)^p`` with
``p = v T / D - 1`` (``p = 1``: a linear ramp, ``D = v T / 2``).  :class:`BrakeProfile` takes
the *slowest* such fall the declaration allows at a speed: the longest ``T`` and smallest ``p``
over the speed fractions that speed can be (a ``joint`` arm's fraction is its fastest joint's
share, which the path speed only bounds from below).

:class:`BrakeCheck` gets the arm's reports as (controller time, path position) pairs — the
position projected on the modelled path (m of tool path, rad of joint path), the time the
controller's stamp — and the latest controller time at which braking must have begun (the hold
sent, plus the declared hold latency, on the controller's clock by the measured offset bound).
An *interval* is two consecutive reports; its speed is their distance over their time.  Over
intervals that begin after that instant (fully braking):

- each must be no faster than the one before (braking never speeds up; a held arm that starts
  again, from a pendant or an external start, fails this at once);
- each must have slowed, against the first, by at least :data:`EVIDENCE` of the slowest fall
  the declaration allows over the time between them;
- the first must have slowed likewise against the interval that contains the brake instant,
  when the arm was cruising into it (the interval before that one as fast as it, within noise):
  then a hold ignored is caught from the second report after the brake instant, i.e. within
  the declared latency plus two feedback periods of the hold; an arm that was still
  accelerating is judged from the third.

A difference smaller than the measurement's noise is no evidence: every comparison allows
:data:`POSITION_NOISE` at both ends of each interval and, on top, the position an error of the
stamps (``jitter_s``, measured from the reports' spacing, never declared) would make at that
speed.  A slow arm therefore may be judged only later, or not at all by this check; the
planner's rest-by check (the arm must stand still once the declared latency and the longest
stop time have passed) stays behind it.

Pure and synchronous: every time is an argument (s, controller clock).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from cospace.robots.stopping import StopData

POSITION_NOISE = 1e-5
"""Bound (m of tool path, rad of joint path) on a report's position error along the path: above
a 20-bit encoder count (6e-6 rad) at 1 m of reach, and the controllers' IK tolerance."""
EVIDENCE = 0.5
"""Share of the declared profile's slowest speed fall that the reports must show: half, so a
controller braking along a somewhat gentler curve than declared at first (jerk-limited onset)
is not taken for one ignoring the hold."""


@dataclass(frozen=True)
class BrakeProfile:
    """The slowest braking a declaration allows, for one arm on one motion.

    Attributes:
        stop: the declared stop data.
        speed_bound: the arm's speed bound along the motion (m/s of tool path, rad/s of joint
            path): full speed, ``speed_fraction = 1``.
        exact_fraction: True when a path speed ``v`` is exactly the fraction ``v /
            speed_bound`` (tool paths); False when it only bounds it from below (joint paths).
    """

    stop: StopData
    speed_bound: float
    exact_fraction: bool

    def _fractions(self, v: float) -> list[float]:
        f = min(max(v / self.speed_bound, 0.0), 1.0) if self.speed_bound > 0 else 1.0
        if self.exact_fraction:
            return [f]
        return [f, *(g for g in self.stop.speed_fraction if g > f)]

    def fall(self, v: float, dt: float) -> float:
        """The least speed drop (same measure per s) from path speed ``v`` over ``dt`` s of
        braking: ``v (1 - (1 - dt/T)^p)`` at the longest ``T`` and smallest ``p`` the
        declaration allows at that speed (0 when it allows no fall so soon)."""
        if v <= 0.0 or dt <= 0.0:
            return 0.0
        T = 0.0
        p = math.inf
        for f in self._fractions(v):
            T = max(T, self.stop.time(f))
            d = self.stop.distance(f)
            p = min(p, max(0.0, v * self.stop.time(f) / d - 1.0) if d > 0.0 else 0.0)
        if T <= 0.0:
            return v  # declared to stop at once
        if p <= 0.0 or not math.isfinite(p):
            return 0.0
        return v * (1.0 - float(max(0.0, 1.0 - dt / T) ** p))


@dataclass(frozen=True)
class _Interval:
    start: float
    end: float
    speed: float
    noise: float
    """Bound (same measure per s) on the error of ``speed`` from position and stamp errors."""

    @property
    def mid(self) -> float:
        return 0.5 * (self.start + self.end)


@dataclass
class BrakeCheck:
    """Reports of one held arm against its declared braking (see the module docstring).

    Attributes:
        brake_by: controller time (s) by which braking must have begun.
        profile: the declared braking.
        jitter_s: bound (s) on the error of a report's stamp.
        samples: (controller time s, path position) of the reports, oldest first: the last
            few before the hold, then every one after.
    """

    brake_by: float
    profile: BrakeProfile
    jitter_s: float = 0.0
    samples: list[tuple[float, float]] = field(default_factory=list)
    verdict: str | None = None
    """Why the reports show the arm not braking (None: no such evidence yet)."""

    def add(self, t: float, s: float) -> str | None:
        """A new report measured at controller time ``t`` (s) at path position ``s``; returns
        :attr:`verdict`.  A report not newer than the last one is ignored."""
        if self.samples and t <= self.samples[-1][0]:
            return self.verdict
        self.samples.append((t, s))
        if self.verdict is None:
            self.verdict = self._judge()
        return self.verdict

    def _interval(self, i: int) -> _Interval:
        (t0, s0), (t1, s1) = self.samples[i - 1], self.samples[i]
        dt = t1 - t0
        v = (s1 - s0) / dt
        noise = (2.0 * POSITION_NOISE + 2.0 * abs(v) * self.jitter_s) / dt
        return _Interval(t0, t1, v, noise)

    def _judge(self) -> str | None:
        n = len(self.samples)
        if n < 2 or self.samples[-2][0] < self.brake_by:
            return None  # the newest interval is not fully braking
        last = self._interval(n - 1)
        braking = [i for i in range(1, n) if self.samples[i - 1][0] >= self.brake_by]
        first = self._interval(braking[0])
        if len(braking) >= 2:
            before = self._interval(n - 2)
            if last.speed > before.speed + last.noise + before.noise:
                return (
                    f"speeding up while held ({before.speed:.4g} -> {last.speed:.4g} per s, "
                    f"{last.end - self.brake_by:.3f} s after braking had to begin)"
                )
            allowed = first.speed - EVIDENCE * self.profile.fall(first.speed, last.mid - first.mid)
            if last.speed > allowed + last.noise + first.noise:
                return self._not_braking(last, allowed)
            return None
        # the first fully braking interval: against the one the brake instant falls in, when
        # the arm was cruising into it
        k = braking[0]
        if k < 3:
            return None
        into, prior = self._interval(k - 1), self._interval(k - 2)
        if into.speed <= 0.0 or abs(into.speed - prior.speed) > into.noise + prior.noise:
            return None  # accelerating (or slowing by itself): judged from the next interval
        allowed = into.speed - EVIDENCE * self.profile.fall(
            into.speed, 0.5 * (last.end - last.start)
        )
        if last.speed > allowed + last.noise + into.noise:
            return self._not_braking(last, allowed)
        return None

    def _not_braking(self, last: _Interval, allowed: float) -> str:
        return (
            f"not braking per its declared stop profile ({last.speed:.4g} per s against at "
            f"most {allowed:.4g}, {last.end - self.brake_by:.3f} s after braking had to begin)"
        )


__all__ = ["EVIDENCE", "POSITION_NOISE", "BrakeCheck", "BrakeProfile"]
