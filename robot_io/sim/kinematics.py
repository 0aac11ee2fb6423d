"""UR5e forward and analytic inverse kinematics from the published DH parameters.

Frames: the world frame is the robot base frame (z up) as the UR controller reports poses;
the tool frame is the flange (no TCP offset). Joint angles are radians, (6,) float64.

The inverse follows the closed form of Hawkins, "Analytic Inverse Kinematics for the
Universal Robots UR-5/UR-10 Arms" (2013): shoulder (2 branches) x wrist (2) x elbow (2) = up
to 8 solutions, every one checked by forward kinematics before it is returned.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from robot_io.errors import UnreachableTargetError
from robot_io.poses import invert

UR5E_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
UR5E_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
UR5E_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
UR5E_JOINT_LIMIT = 2.0 * math.pi  # +-360 deg on every joint of a UR5e

_TWO_PI = 2.0 * math.pi


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """(4, 4) standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _wrap_pi(x: float) -> float:
    """Angle wrapped into [-pi, pi)."""
    return (x + math.pi) % _TWO_PI - math.pi


class UR5eKinematics:
    """FK/IK of a UR5e flange in its base frame.

    joint_limits: (lower (6,), upper (6,)) in radians; default +-2 pi on every joint.
    `ik` returns solutions wrapped into [-pi, pi) (always inside the default limits);
    `ik_nearest` picks, per joint, the 2 pi-equivalent closest to a reference inside limits.
    """

    def __init__(
        self,
        d: Sequence[float] = UR5E_D,
        a: Sequence[float] = UR5E_A,
        alpha: Sequence[float] = UR5E_ALPHA,
        joint_limits: tuple[Sequence[float], Sequence[float]] | None = None,
    ) -> None:
        self.d = tuple(float(v) for v in d)
        self.a = tuple(float(v) for v in a)
        self.alpha = tuple(float(v) for v in alpha)
        if joint_limits is None:
            joint_limits = ((-UR5E_JOINT_LIMIT,) * 6, (UR5E_JOINT_LIMIT,) * 6)
        self.lower = np.asarray(joint_limits[0], dtype=np.float64).reshape(6)
        self.upper = np.asarray(joint_limits[1], dtype=np.float64).reshape(6)

    # ---- forward -----------------------------------------------------------------------

    def fk_all(self, q: np.ndarray | Sequence[float]) -> list[np.ndarray]:
        """(6,) joints -> the 7 poses T_base_frame_i, i = 0..6 (frame 6 = flange)."""
        q = np.asarray(q, dtype=np.float64).reshape(6)
        T = np.eye(4)
        out = [T]
        for i in range(6):
            T = T @ _dh(q[i], self.d[i], self.a[i], self.alpha[i])
            out.append(T)
        return out

    def fk(self, q: np.ndarray | Sequence[float]) -> np.ndarray:
        """(6,) joints in radians -> (4, 4) T_base_tool (flange pose in the base frame)."""
        return self.fk_all(q)[-1]

    @property
    def reach(self) -> float:
        """Largest shoulder-to-wrist-center distance |a2| + |a3| in meters."""
        return abs(self.a[1]) + abs(self.a[2])

    def within_limits(self, q: np.ndarray | Sequence[float]) -> bool:
        q = np.asarray(q, dtype=np.float64).reshape(6)
        return bool(np.all(q >= self.lower - 1e-12) and np.all(q <= self.upper + 1e-12))

    # ---- inverse -----------------------------------------------------------------------

    def ik(self, T_base_tool: np.ndarray, tol: float = 1e-6) -> list[np.ndarray]:
        """All (up to 8) joint solutions (6,) for a (4, 4) flange pose, wrapped to [-pi, pi).

        Every returned solution reproduces the pose within `tol` (meters and radians).
        An empty list means the pose is out of reach.
        """
        T = np.asarray(T_base_tool, dtype=np.float64)
        d1, _, _, d4, d5, d6 = self.d
        a2, a3 = self.a[1], self.a[2]
        R, p = T[:3, :3], T[:3, 3]
        p05 = p - d6 * R[:, 2]  # wrist center (frame 5 origin)
        r = math.hypot(p05[0], p05[1])
        if r < abs(d4) - 1e-12:
            return []  # wrist center inside the shoulder-offset cylinder
        phi = math.atan2(p05[1], p05[0])
        psi = math.asin(max(-1.0, min(1.0, d4 / r)))
        sols: list[np.ndarray] = []
        for q1 in (phi + psi, phi + math.pi - psi):
            s1, c1 = math.sin(q1), math.cos(q1)
            c5 = (p[0] * s1 - p[1] * c1 - d4) / d6
            if abs(c5) > 1.0 + 1e-9:
                continue
            c5 = max(-1.0, min(1.0, c5))
            acos5 = math.acos(c5)
            # z1 (the axis of joints 2-4) expressed in the tool frame
            w = R.T @ np.array([s1, -c1, 0.0])
            for q5 in (acos5, -acos5):
                s5 = math.sin(q5)
                q6 = 0.0 if abs(s5) < 1e-10 else math.atan2(-w[1] / s5, w[0] / s5)
                T01 = _dh(q1, d1, 0.0, self.alpha[0])
                T45 = _dh(q5, d5, 0.0, self.alpha[4])
                T56 = _dh(q6, d6, 0.0, self.alpha[5])
                T14 = invert(T01) @ T @ invert(T45 @ T56)
                px, py = T14[0, 3], T14[1, 3]  # frame 3 origin in the joint-2 plane
                c3 = (px * px + py * py - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
                if abs(c3) > 1.0 + 1e-9:
                    continue
                c3 = max(-1.0, min(1.0, c3))
                acos3 = math.acos(c3)
                for q3 in (acos3, -acos3):
                    q2 = math.atan2(py, px) - math.atan2(a3 * math.sin(q3), a2 + a3 * math.cos(q3))
                    q4 = math.atan2(T14[1, 0], T14[0, 0]) - q2 - q3
                    q = np.array([_wrap_pi(v) for v in (q1, q2, q3, q4, q5, q6)])
                    if self._matches(q, T, tol) and not any(
                        np.allclose(q, s, atol=1e-9) for s in sols
                    ):
                        sols.append(q)
        return sols

    def _matches(self, q: np.ndarray, T: np.ndarray, tol: float) -> bool:
        F = self.fk(q)
        if np.linalg.norm(F[:3, 3] - T[:3, 3]) > tol:
            return False
        cos_angle = (np.trace(F[:3, :3].T @ T[:3, :3]) - 1.0) / 2.0
        return math.acos(max(-1.0, min(1.0, cos_angle))) <= max(tol, 2e-8)

    def _unwrap_near(self, q: np.ndarray, q_ref: np.ndarray) -> np.ndarray | None:
        """Per joint, the q + 2 pi k inside the limits closest to q_ref; None if none fits."""
        out = np.empty(6)
        for j in range(6):
            k = round((q_ref[j] - q[j]) / _TWO_PI)
            best = None
            for kk in (k - 1, k, k + 1):
                v = q[j] + kk * _TWO_PI
                if self.lower[j] - 1e-12 <= v <= self.upper[j] + 1e-12 and (
                    best is None or abs(v - q_ref[j]) < abs(best - q_ref[j])
                ):
                    best = v
            if best is None:
                return None
            out[j] = best
        return out

    def ik_candidates(self, T_base_tool: np.ndarray, q_ref: np.ndarray) -> list[np.ndarray]:
        """IK solutions unwrapped next to q_ref inside the limits, nearest first."""
        q_ref = np.asarray(q_ref, dtype=np.float64).reshape(6)
        cands = [self._unwrap_near(q, q_ref) for q in self.ik(T_base_tool)]
        cands = [q for q in cands if q is not None]
        cands.sort(key=lambda q: float(np.sum((q - q_ref) ** 2)))
        return cands

    def ik_nearest(
        self, T_base_tool: np.ndarray, q_ref: np.ndarray | Sequence[float]
    ) -> np.ndarray:
        """(6,) the solution inside the joint limits closest to q_ref (Euclidean in joints).

        Raises UnreachableTargetError with the pose when there is none.
        """
        T = np.asarray(T_base_tool, dtype=np.float64)
        q_ref = np.asarray(q_ref, dtype=np.float64).reshape(6)
        sols = self.ik(T)
        cands = [c for c in (self._unwrap_near(q, q_ref) for q in sols) if c is not None]
        if not cands:
            why = (
                f"all {len(sols)} inverse-kinematics solutions are outside the joint limits"
                if sols
                else f"no inverse-kinematics solution (reach {self.reach:.3f} m from the shoulder)"
            )
            raise UnreachableTargetError(
                f"expected a reachable UR5e flange pose, got position "
                f"{np.round(T[:3, 3], 4).tolist()} m, rotation vector "
                f"{np.round(Rotation.from_matrix(T[:3, :3]).as_rotvec(), 4).tolist()} rad: {why}"
            )
        return min(cands, key=lambda q: float(np.sum((q - q_ref) ** 2)))
