"""Pose helpers. Poses are 4x4 float64 homogeneous matrices named T_<to>_<from>.

scipy's Rotation is imported where it is used: scipy.spatial takes ~0.45 s to import, half
of every robolabel command's start and of every relabel worker's, and the labeler does not
need it."""

from __future__ import annotations

import numpy as np


def make_pose(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) pose."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) pose without a general matrix inverse."""
    R, t = T[:3, :3], T[:3, 3]
    return make_pose(R.T, -R.T @ t)


def from_xyz_rotvec(p: np.ndarray | list[float]) -> np.ndarray:
    """UR-style pose vector [x, y, z, rx, ry, rz] (axis-angle) -> (4, 4) pose."""
    from scipy.spatial.transform import Rotation

    p = np.asarray(p, dtype=np.float64)
    return make_pose(Rotation.from_rotvec(p[3:6]).as_matrix(), p[:3])


def to_xyz_rotvec(T: np.ndarray) -> np.ndarray:
    """(4, 4) pose -> UR-style pose vector [x, y, z, rx, ry, rz]."""
    from scipy.spatial.transform import Rotation

    return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_rotvec()])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """T_world_camera for an OpenCV camera (z forward, y down) at `eye` looking at `target`.

    `up` is the world direction that should appear up in the image (default +z world).
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along `up`: pick any image x
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.column_stack([x, y, z]), eye)


def rotation_angle(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Angle in radians of the rotation between two poses."""
    R = T_a[:3, :3].T @ T_b[:3, :3]
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def translation_distance(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Distance in meters between the origins of two poses."""
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))


def small_perturbation(rng: np.random.Generator, sigma_t: float, sigma_r: float) -> np.ndarray:
    """A random rigid motion with Gaussian translation (m) and rotation (rad) per axis."""
    from scipy.spatial.transform import Rotation

    return make_pose(
        Rotation.from_rotvec(rng.normal(0.0, sigma_r, 3)).as_matrix(), rng.normal(0.0, sigma_t, 3)
    )
