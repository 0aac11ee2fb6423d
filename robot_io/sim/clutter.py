"""Cluttered scenes: put one more object into the workcell without clearing it.

The new object lands next to or across an earlier one (or on the free floor when nothing is
there yet): it is stacked on what lies under it, and when the support under one end of its
long axis is clearly higher than under the other it leans, one end low, the other resting
on the earlier object. No physics: the pose is the one where the object's surface points
(a grid over its bounding box, rotated) sit just above the scene's top surface, found by
casting rays straight down onto the earlier objects (Open3D RaycastingScene).

Frames: everything here is in the workcell frame (interior floor at z = 0, z up).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from robot_io.errors import RobotIOError
from robot_io.poses import make_pose
from robot_io.sim.objects import REST_ROTATIONS, Mesh, ObjectSpec

CLEARANCE = 0.001  # m between the new object and what it rests on
LEAN_STEP = 0.015  # m: support this much higher under one end than the other -> lean
MAX_LEAN = np.deg2rad(40.0)
SAMPLES = 9  # surface points per bounding-box edge
CHOICES = 4  # valid poses drawn per object; the lowest is taken


def box_points(size: np.ndarray) -> np.ndarray:
    """(N, 3) points on the surface of a box of `size` centered at the origin (a grid of
    SAMPLES x SAMPLES per face)."""
    g = np.linspace(-0.5, 0.5, SAMPLES)
    a, b = np.meshgrid(g, g)
    a, b = a.ravel(), b.ravel()
    faces = []
    for axis in range(3):
        u, v = [i for i in range(3) if i != axis]
        for side in (-0.5, 0.5):
            p = np.zeros((len(a), 3))
            p[:, axis], p[:, u], p[:, v] = side, a, b
            faces.append(p)
    return np.concatenate(faces) * np.asarray(size, float)


class TopSurface:
    """The height (workcell z, m) of the scene's top surface under xy points: the floor
    (0) or the highest earlier object there. meshes: earlier objects in the workcell frame."""

    def __init__(self, meshes: list[Mesh], ceiling: float) -> None:
        self.ceiling = ceiling
        self.scene = None
        if meshes:
            m = Mesh.concat(meshes)
            self.scene = o3d.t.geometry.RaycastingScene()
            self.scene.add_triangles(
                o3d.core.Tensor(m.vertices.astype(np.float32)),
                o3d.core.Tensor(m.triangles.astype(np.uint32)),
            )

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(N,) top-surface height under (N, 2) points."""
        if self.scene is None:
            return np.zeros(len(xy))
        rays = np.zeros((len(xy), 6), np.float32)
        rays[:, :2] = xy
        rays[:, 2] = self.ceiling
        rays[:, 5] = -1.0
        t = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return np.where(np.isfinite(t), self.ceiling - t, 0.0).clip(min=0.0)


def resting_z(R: np.ndarray, center_xy: np.ndarray, size: np.ndarray, top: TopSurface) -> float:
    """z of the object's center (rotation R, bounding box `size`) so that every surface
    point sits CLEARANCE above the top surface under it, and one touches it."""
    p = box_points(size) @ R.T
    h = top.height(p[:, :2] + center_xy)
    return float(np.max(h - p[:, 2])) + CLEARANCE


def clutter_pose(
    spec: ObjectSpec,
    earlier: list[tuple[np.ndarray, Mesh]],
    interior: np.ndarray,
    region: np.ndarray,
    rng: np.random.Generator,
    attempts: int = 60,
) -> tuple[np.ndarray, str]:
    """(T_workcell_object (4, 4), rest) for one more object in a workcell holding `earlier`
    objects ((T_workcell_object, mesh in its own frame) each). interior: (2, 3) box;
    region: (2, 2) preferred x/y range (in view of the grid's middle viewpoint)."""
    meshes = [m.transformed(T) for T, m in earlier]
    (x0, y0, _), (x1, y1, z1) = interior
    top = TopSurface(meshes, z1 + 0.05)
    centers = [T[:2, 3] for T, _ in earlier]
    radii = [float(np.linalg.norm(m.bounds()[1][:2] - m.bounds()[0][:2])) / 2 for m in meshes]
    size = np.asarray(spec.size, float)
    found: list[tuple[float, np.ndarray, str]] = []  # (top z, pose, rest)
    for _ in range(attempts):
        rest = str(rng.choice(spec.rests))
        yaw = float(rng.uniform(0.0, 2 * np.pi))
        R = Rotation.from_euler("z", yaw).as_matrix() @ REST_ROTATIONS[rest]
        ext = np.abs(R) @ size
        if centers:  # overlap an earlier object: stacked on it, leaning on it, or touching
            j = int(rng.integers(len(centers)))
            d = rng.uniform(0.3, 1.1) * (radii[j] + np.linalg.norm(ext[:2]) / 2)
            a = rng.uniform(0.0, 2 * np.pi)
            c = centers[j] + d * np.array([np.cos(a), np.sin(a)])
        else:
            c = rng.uniform(region[:, 0], region[:, 1])
        lo = np.array([x0, y0]) + ext[:2] / 2 + 0.005
        hi = np.array([x1, y1]) - ext[:2] / 2 - 0.005
        if np.any(lo > hi):
            continue
        c = np.clip(c, np.maximum(lo, region[:, 0]), np.minimum(hi, region[:, 1]))
        c = np.clip(c, lo, hi)
        R = _lean(R, size, c, top, rng)
        z = resting_z(R, c, size, top)
        ext = np.abs(R) @ size
        inside = np.all(c - ext[:2] / 2 >= [x0, y0]) and np.all(c + ext[:2] / 2 <= [x1, y1])
        if inside and z + ext[2] / 2 < z1 - 0.01:
            found.append((z + ext[2] / 2, make_pose(R, [c[0], c[1], z]), rest))
            if len(found) == CHOICES:
                break
    if found:  # the lowest of a few: piles stay low, stacks and leans still happen
        _, T, rest = min(found, key=lambda f: f[0])
        return T, rest
    raise RobotIOError(
        f"could not add {spec.name} to the cluttered workcell in {attempts} tries: the "
        f"{len(earlier)} objects in it leave it no room inside the walls and under the "
        f"{z1 * 1000:.0f} mm ceiling. The rounds so far are saved and can be labeled; for "
        "more objects use the tote (--workcell tote) or a new session with fewer objects"
    )


def _lean(
    R: np.ndarray, size: np.ndarray, c: np.ndarray, top: TopSurface, rng: np.random.Generator
) -> np.ndarray:
    """R tilted about the object's horizontal short axis when the support under one end of
    its long horizontal axis is LEAN_STEP higher than under the other (half of the time)."""
    ext = np.abs(R) @ size
    long_axis = np.array([1.0, 0.0, 0.0]) if ext[0] >= ext[1] else np.array([0.0, 1.0, 0.0])
    half = float(ext[:2].max()) / 2
    s = np.linspace(-half, half, 2 * SAMPLES)
    across = np.cross([0.0, 0.0, 1.0], long_axis)
    w = float(ext[:2].min()) / 2
    pts = [c + si * long_axis[:2] + t * across[:2] for si in s for t in np.linspace(-w, w, 5)]
    h = top.height(np.array(pts)).reshape(len(s), 5).max(axis=1)
    h_neg, h_pos = float(h[:SAMPLES].max()), float(h[SAMPLES:].max())
    if abs(h_pos - h_neg) < LEAN_STEP or rng.uniform() < 0.5:
        return R
    angle = min(np.arctan2(abs(h_pos - h_neg), 1.8 * half), MAX_LEAN)
    sign = 1.0 if h_pos > h_neg else -1.0  # raise the +long end when its support is higher
    tilt = Rotation.from_rotvec(-sign * angle * across).as_matrix()
    return tilt @ R
