"""The emulated controller's path generator: speed profiles, straight tool lines, joint lines.

A PTP command is executed as (paper §6):

1. ``timing.command_overhead_s`` standing still (the controller accepting and settling);
2. a motion along the path model of the arm, timed by a trapezoidal speed profile: constant
   acceleration ``a = v_max / t_acc`` up to ``v_max``, cruise, symmetric deceleration; a move
   too short to reach ``v_max`` gets a triangular profile (peak ``sqrt(a L)``).

Path models:

- :class:`ToolLine` (``path_model = "linear"``): the tool centre point moves on the straight
  segment from the start to the target position (m, in W) while the orientation is slerped,
  both driven by the same normalised path parameter ``u`` in [0, 1].
- :class:`JointLine` (``path_model = "joint"``, and every PTP move given as a joint target):
  a straight line in configuration space, ``q(u) = q0 + u (q1 - q0)``.

Units: m, rad, s.  Frames: W (workspace), poses ``X_WT`` are 4x4 homogeneous matrices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cospace.robots.cell import TimingConfig
from cospace.robots.frames import MM

FloatArray = npt.NDArray[np.float64]

DEFAULT_MAX_TOOL_ANGULAR_SPEED = 1.0
"""Tool angular speed limit (rad/s) for re-orientations.  The paper gives only the linear tool
speed (100 mm/s); this is an assumption of the emulator, used only when a move turns the tool
so much that its rotation, not its translation, decides the duration.  The acceleration time
is the cell's ``accel_time_s``."""


@dataclass(frozen=True)
class TrapezoidProfile:
    """Trapezoidal (or triangular) rest-to-rest speed profile over a distance.

    ``length`` is the distance to travel (m, or rad for angular profiles), ``max_speed`` the
    cruise speed (per s) and ``accel`` the acceleration (per s²).  ``s(t)`` is the distance
    travelled after ``t`` seconds, clamped to [0, length].
    """

    length: float
    max_speed: float
    accel: float

    def __post_init__(self) -> None:
        if self.length < 0.0:
            raise ValueError(f"length must be non-negative (got {self.length})")
        if self.max_speed <= 0.0 or self.accel <= 0.0:
            raise ValueError("max_speed and accel must be positive")

    @classmethod
    def for_tool(cls, length: float, timing: TimingConfig) -> TrapezoidProfile:
        """Profile for a tool translation of ``length`` m with the cell's speed and accel time."""
        v = timing.max_speed_mm_s * MM
        return cls(length, v, v / timing.accel_time_s)

    @property
    def triangular(self) -> bool:
        """True when the move is too short to reach ``max_speed``."""
        return self.length < self.max_speed * self.max_speed / self.accel

    @property
    def peak_speed(self) -> float:
        """Highest speed reached (per s)."""
        if self.triangular:
            return math.sqrt(self.accel * self.length)
        return self.max_speed

    @property
    def accel_duration(self) -> float:
        """Duration (s) of the acceleration (and of the deceleration) phase."""
        return self.peak_speed / self.accel

    @property
    def duration(self) -> float:
        """Total duration (s) of the profile."""
        if self.length == 0.0:
            return 0.0
        ta = self.accel_duration
        cruise = self.length - self.peak_speed * ta  # distance covered at peak speed
        return 2.0 * ta + max(0.0, cruise) / self.peak_speed

    def s(self, t: float) -> float:
        """Distance travelled (m or rad) after ``t`` s, in [0, length]."""
        if self.length == 0.0 or t <= 0.0:
            return 0.0
        T = self.duration
        if t >= T:
            return self.length
        ta = self.accel_duration
        vp = self.peak_speed
        if t < ta:
            return 0.5 * self.accel * t * t
        if t <= T - ta:
            return 0.5 * vp * ta + vp * (t - ta)
        r = T - t
        return self.length - 0.5 * self.accel * r * r

    def u(self, t: float) -> float:
        """Normalised path parameter in [0, 1] after ``t`` s (0 for a zero-length profile)."""
        if self.length == 0.0:
            return 1.0 if t > 0.0 else 0.0
        return self.s(t) / self.length

    def u_array(self, t: FloatArray) -> FloatArray:
        """:meth:`u` for an array of times (s)."""
        t = np.asarray(t, dtype=np.float64)
        if self.length == 0.0:
            return np.where(t > 0.0, 1.0, 0.0)
        T = self.duration
        ta = self.accel_duration
        vp = self.peak_speed
        a = self.accel
        tc = np.clip(t, 0.0, T)
        r = T - tc
        s = np.where(
            tc < ta,
            0.5 * a * tc * tc,
            np.where(tc <= T - ta, 0.5 * vp * ta + vp * (tc - ta), self.length - 0.5 * a * r * r),
        )
        return np.asarray(np.clip(s / self.length, 0.0, 1.0), dtype=np.float64)


def slowest(profiles: list[TrapezoidProfile]) -> TrapezoidProfile | None:
    """The profile of longest duration among those with non-zero length, or None."""
    moving = [p for p in profiles if p.length > 0.0]
    if not moving:
        return None
    return max(moving, key=lambda p: p.duration)


def rotation_log(R: FloatArray) -> FloatArray:
    """Rotation vector (3,) (axis times angle, rad) of the rotation matrix ``R``."""
    c = max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]], dtype=np.float64)
    if angle < 1e-9:
        return 0.5 * w
    if math.pi - angle < 1e-6:
        # Near pi: axis from the symmetric part, R + I = 2 a a^T (sign is arbitrary).
        B = (R + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / math.sqrt(max(float(B[k, k]), 1e-12))
        return np.asarray(axis / np.linalg.norm(axis) * angle, dtype=np.float64)
    return np.asarray(w * (angle / (2.0 * math.sin(angle))), dtype=np.float64)


def rotation_exp(w: FloatArray) -> FloatArray:
    """Rotation matrix of the rotation vector ``w`` (3,), rad (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.asarray(np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K))


@dataclass(frozen=True, eq=False)
class ToolLine:
    """Straight tool line from ``X_start`` to ``X_end`` (4x4 tool poses, m): lerp + slerp.

    The poses may be in any one frame (the controller uses its base frame B); the path is
    frame-independent under rigid transforms.
    """

    X_start: FloatArray
    X_end: FloatArray

    @property
    def length(self) -> float:
        """Length (m) of the tool centre point's straight segment."""
        return float(np.linalg.norm(self.X_end[:3, 3] - self.X_start[:3, 3]))

    @property
    def rotation(self) -> FloatArray:
        """Rotation vector (3,) taking the start orientation to the end one, in the tool frame."""
        return rotation_log(self.X_start[:3, :3].T @ self.X_end[:3, :3])

    @property
    def angle(self) -> float:
        """Re-orientation angle (rad) along the line."""
        return float(np.linalg.norm(self.rotation))

    def poses(self, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Positions (n, 3) and rotations (n, 3, 3) at the path parameters ``u`` (n,)."""
        u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
        p0 = self.X_start[:3, 3]
        P = p0 + u[:, None] * (self.X_end[:3, 3] - p0)
        w = self.rotation
        angle = float(np.linalg.norm(w))
        R0 = self.X_start[:3, :3]
        if angle < 1e-12:
            return P, np.broadcast_to(R0, (len(u), 3, 3)).copy()
        k = w / angle
        K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        a = u * angle
        E = np.eye(3) + np.sin(a)[:, None, None] * K + (1.0 - np.cos(a))[:, None, None] * (K @ K)
        return P, np.asarray(R0 @ E, dtype=np.float64)

    def pose(self, u: float) -> FloatArray:
        """Pose (4x4) at path parameter ``u`` in [0, 1]."""
        u = min(1.0, max(0.0, u))
        X = np.eye(4)
        X[:3, 3] = self.X_start[:3, 3] + u * (self.X_end[:3, 3] - self.X_start[:3, 3])
        X[:3, :3] = self.X_start[:3, :3] @ rotation_exp(u * self.rotation)
        return X

    def profile(self, timing: TimingConfig) -> TrapezoidProfile | None:
        """The timing profile: the slower of the translation and the rotation profiles.

        None for a move that neither translates nor turns the tool.
        """
        v_rot = DEFAULT_MAX_TOOL_ANGULAR_SPEED
        rot = TrapezoidProfile(self.angle, v_rot, v_rot / timing.accel_time_s)
        return slowest([TrapezoidProfile.for_tool(self.length, timing), rot])


@dataclass(frozen=True, eq=False)
class JointLine:
    """Straight line in configuration space from ``q_start`` to ``q_end`` (rad, shape (nq,))."""

    q_start: FloatArray
    q_end: FloatArray

    def q(self, u: float) -> FloatArray:
        """Configuration (rad) at path parameter ``u`` in [0, 1]."""
        u = min(1.0, max(0.0, u))
        return np.asarray(self.q_start + u * (self.q_end - self.q_start), dtype=np.float64)

    def profile(
        self,
        timing: TimingConfig,
        chord_length: float,
        max_joint_speed: tuple[float, ...] | None,
    ) -> TrapezoidProfile | None:
        """The timing profile: the slowest of the tool-chord profile and the per-joint ones.

        ``chord_length`` is the distance (m) between the tool positions at the ends;
        ``max_joint_speed`` (rad/s per joint), if given, limits each joint with the cell's
        acceleration time.  None for a move that changes nothing.
        """
        profiles = [TrapezoidProfile.for_tool(chord_length, timing)]
        if max_joint_speed is not None:
            dq = np.abs(self.q_end - self.q_start)
            for j, v in enumerate(max_joint_speed):
                profiles.append(TrapezoidProfile(float(dq[j]), v, v / timing.accel_time_s))
        return slowest(profiles)


def motion_duration(profile: TrapezoidProfile | None) -> float:
    """Duration (s) of a motion timed by ``profile`` (0 for None)."""
    return 0.0 if profile is None else profile.duration


def path_parameter(profile: TrapezoidProfile | None, t: float) -> float:
    """Normalised path parameter in [0, 1] at ``t`` s into a motion timed by ``profile``."""
    if profile is None:
        return 1.0
    return profile.u(t)
