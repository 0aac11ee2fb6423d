"""Motions of the simulated UR controller: a path of joint samples run under the trapezoid.

moveJ interpolates joints; moveL samples the straight tool path (positions linearly, the
rotation by slerp) every 5 mm and solves IK along it from the start joints, refusing a path
that needs a joint jump (a singularity or wrist flip), as the real controller does.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from robot_io.errors import UnreachableTargetError
from robot_io.motion_profile import trapezoid_fraction, trapezoid_time
from robot_io.poses import rotation_angle

MAX_JOINT_JUMP = 0.5  # rad between two 5 mm waypoints of a moveL: a singularity


@dataclass
class Motion:
    """A planned motion: joint samples along a path parameter, and its speed profile.

    q_samples: (K, 6) joints at evenly spaced path fractions 0..1; length in the units of
    v and a (m for moveL, rad of the leading axis for moveJ); t0 the start (monotonic s);
    duration already multiplied by time_scale."""

    kind: str  # "moveJ" | "moveL"
    q_samples: np.ndarray
    length: float
    v: float
    a: float
    t0: float
    time_scale: float
    asynchronous: bool

    @property
    def duration(self) -> float:
        return trapezoid_time(self.length, self.v, self.a) * self.time_scale

    def fraction_at(self, now: float) -> float:
        """Path fraction 0..1 reached at time `now`."""
        if self.duration <= 0.0 or now >= self.t0 + self.duration:
            return 1.0
        t = (now - self.t0) / self.time_scale if self.time_scale > 0 else math.inf
        return trapezoid_fraction(t, self.length, self.v, self.a)

    def joints_at(self, now: float) -> tuple[np.ndarray, bool]:
        """(6,) joints at time `now` and whether the motion is over."""
        if self.duration <= 0.0 or now >= self.t0 + self.duration:
            return self.q_samples[-1].copy(), True
        return self.joints_at_fraction(self.fraction_at(now)), False

    def joints_at_fraction(self, s: float) -> np.ndarray:
        """(6,) joints at path fraction s (0..1), interpolated between the samples."""
        x = min(max(s, 0.0), 1.0) * (len(self.q_samples) - 1)
        i = min(int(x), len(self.q_samples) - 2)
        w = x - i
        return (1.0 - w) * self.q_samples[i] + w * self.q_samples[i + 1]

    def describe(self) -> dict[str, float | str]:
        """JSON-able kind, path length, caps and duration (for the simulator's state)."""
        return {
            "kind": self.kind,
            "length": self.length,
            "v": self.v,
            "a": self.a,
            "duration": self.duration,
        }


def plan_line(
    q0: np.ndarray,
    T0: np.ndarray,
    T1: np.ndarray,
    ik: Callable[[np.ndarray, np.ndarray], np.ndarray],
) -> tuple[np.ndarray, float]:
    """(K, 6) joints along the straight tool path from T0 (at joints q0) to T1, and its
    length in meters (a rotation counts as the travel of a point 0.1 m from the TCP).

    ik(T_tool, q_ref) -> (6,) joints nearest q_ref; UnreachableTargetError on a jump."""
    from scipy.spatial.transform import Rotation, Slerp

    d = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    length = max(d, 0.1 * rotation_angle(T0, T1))
    n = int(min(max(math.ceil(length / 0.005), 1), 200)) + 1
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
    samples = [np.asarray(q0, dtype=np.float64)]
    for s in np.linspace(0.0, 1.0, n)[1:]:
        T = np.eye(4)
        T[:3, :3] = slerp([s]).as_matrix()[0]
        T[:3, 3] = (1.0 - s) * T0[:3, 3] + s * T1[:3, 3]
        if s == 1.0:
            T = T1
        samples.append(ik(T, samples[-1]))
    q_samples = np.stack(samples)
    jump = float(np.max(np.abs(np.diff(q_samples, axis=0))))
    if jump > MAX_JOINT_JUMP:
        p = np.round(T1[:3, 3], 4).tolist()
        raise UnreachableTargetError(
            f"moveL to {p}: the linear path needs a {jump:.2f} rad joint jump between "
            "waypoints (singularity); use moveJ"
        )
    return q_samples, length
