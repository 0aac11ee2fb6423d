"""The trapezoidal velocity profile of a rest-to-rest motion (the one copy of it).

A UR controller runs moveL / moveJ under a speed cap v and an acceleration a: accelerate at
a, cruise at v, decelerate at a. A move too short to reach v is a triangle. The simulated
arm (motion time), the UR backend (its deadline for a move) and the UR controller simulator
(where the arm is at time t) all use these two functions. Units are those of the caller
(m, m/s, m/s^2 for a tool path; rad, rad/s, rad/s^2 for a joint), times in seconds.
"""

from __future__ import annotations

import math


def trapezoid_time(length: float, v: float, a: float) -> float:
    """Seconds to travel `length` from rest to rest with speed cap v and acceleration a."""
    length = abs(float(length))
    if length == 0.0:
        return 0.0
    v, a = max(float(v), 1e-9), max(float(a), 1e-9)
    if length < v * v / a:  # never reaches v: triangular profile
        return 2.0 * math.sqrt(length / a)
    return length / v + v / a


def trapezoid_fraction(t: float, length: float, v: float, a: float) -> float:
    """Fraction (0..1) of `length` covered t seconds into the same rest-to-rest motion."""
    length = abs(float(length))
    total = trapezoid_time(length, v, a)
    if length == 0.0 or t >= total:
        return 1.0
    if t <= 0.0:
        return 0.0
    v, a = max(float(v), 1e-9), max(float(a), 1e-9)
    if length < v * v / a:
        t_acc, v_peak = total / 2.0, math.sqrt(length * a)
    else:
        t_acc, v_peak = v / a, v
    if t < t_acc:
        s = 0.5 * a * t * t
    elif t < total - t_acc:
        s = 0.5 * a * t_acc * t_acc + v_peak * (t - t_acc)
    else:
        r = total - t
        s = length - 0.5 * a * r * r
    return min(max(s / length, 0.0), 1.0)
