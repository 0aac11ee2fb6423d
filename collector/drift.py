"""Background drift: did the workcell move since the background pass?

Every `every_rounds` object rounds and at the end of the session (DriftConfig), a few views
of the empty workcell are captured again as their own pass (`background-NNN`, after NNN
rounds) and each is compared with the first pass's frame of the same view:

- 2D: the image shift between the two color frames (phase correlation, sub-pixel), px;
- depth: the median depth change over the pixels valid in both, m;
- 3D: point-to-plane ICP of the re-captured points onto the first pass's (world frame,
  both at the arm's reported poses): the rigid motion of the workcell; drift_m is the
  length of its translation.

The pass's drift is the median over its views. Beyond `bound_m`, the rounds since the
previous background pass are marked (the workcell had moved by the time they were taken,
when exactly is not known), and `Session.background_for` labels them against this
re-capture instead of the first pass. The figures are journaled as a "drift" event and
told to the operator.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from datasets.errors import SessionError
from datasets.session import (
    BACKGROUND,
    Session,
    background_position,
    round_pass,
)
from robot_io.types import RGBDFrame


@dataclass
class DriftConfig:
    """every_rounds: re-capture the background views after every k object rounds (0 =
    never mid-session); at_end: once more after the last round; views: which viewpoint
    ids ([] = three spread over the grid: first, middle, last); bound_m: a drift beyond
    this marks the rounds since the previous check; voxel_m, max_correspondence_m: ICP."""

    every_rounds: int = 0
    at_end: bool = True
    views: list[int] = field(default_factory=list)
    bound_m: float = 0.005
    voxel_m: float = 0.005
    max_correspondence_m: float = 0.03

    def __post_init__(self) -> None:
        if self.every_rounds < 0:
            raise SessionError(f"expected drift.every_rounds >= 0, got {self.every_rounds}")
        if self.bound_m <= 0:
            raise SessionError(f"expected drift.bound_m > 0, got {self.bound_m}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DriftConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SessionError(f"unknown [collect.drift] key(s) {unknown}; known: {sorted(known)}")
        return cls(**d)

    def pick_views(self, grid_views: list[int]) -> list[int]:
        """The viewpoint ids to re-capture (checked against the grid)."""
        if not self.views:
            n = len(grid_views)
            return sorted({grid_views[0], grid_views[n // 2], grid_views[-1]})
        missing = sorted(set(self.views) - set(grid_views))
        if missing:
            raise SessionError(f"drift.views {missing} are not in the grid {grid_views}")
        return list(dict.fromkeys(self.views))

    def recapture_after(self, n_rounds: int) -> list[int]:
        """Round counts after which a background re-capture is taken."""
        at = set()
        if self.every_rounds:
            at |= set(range(self.every_rounds, n_rounds, self.every_rounds))
        if self.at_end and n_rounds > 0:
            at.add(n_rounds)
        return sorted(at)


def _world_points(frame: RGBDFrame, voxel_m: float) -> Any:
    import open3d as o3d

    pts, _ = frame.points_camera()
    T = frame.T_world_camera
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts @ T[:3, :3].T + T[:3, 3]))
    return cloud.voxel_down_sample(voxel_m)


def compare_views(first: RGBDFrame, again: RGBDFrame, config: DriftConfig) -> dict[str, Any]:
    """Drift figures of one view: 2D shift (px), median depth change (m), ICP motion (m)."""
    import open3d as o3d
    from skimage.registration import phase_cross_correlation

    g0 = cv2.cvtColor(first.color, cv2.COLOR_RGB2GRAY).astype(np.float32)
    g1 = cv2.cvtColor(again.color, cv2.COLOR_RGB2GRAY).astype(np.float32)
    shift, _, _ = phase_cross_correlation(g0, g1, upsample_factor=10, normalization=None)
    both = (first.depth > 0) & (again.depth > 0)
    depth_change = float(np.median(again.depth[both] - first.depth[both])) if both.any() else 0.0
    src, dst = _world_points(again, config.voxel_m), _world_points(first, config.voxel_m)
    out: dict[str, Any] = {
        "shift_px": [round(float(shift[1]), 2), round(float(shift[0]), 2)],  # (du, dv)
        "depth_change_m": round(depth_change, 5),
    }
    if len(src.points) < 100 or len(dst.points) < 100:
        out.update(drift_m=None, note="too few depth points for ICP")
        return out
    radius = 4 * config.voxel_m
    dst.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    reg = o3d.pipelines.registration.registration_icp(
        src, dst, config.max_correspondence_m, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50),
    )  # fmt: skip
    # reg moves the re-capture onto the first pass: the workcell moved by its inverse
    moved = np.linalg.inv(reg.transformation)
    out.update(
        drift_m=round(float(np.linalg.norm(moved[:3, 3])), 5),
        translation_m=[round(float(v), 5) for v in moved[:3, 3]],
        fitness=round(float(reg.fitness), 4),
        rmse_m=round(float(reg.inlier_rmse), 5),
    )
    return out


def check_drift(session: Session, pass_name: str, config: DriftConfig) -> dict[str, Any]:
    """Compare a background re-capture with the first pass and journal the "drift" event
    (see the module docstring); returns the event."""
    views: dict[str, Any] = {}
    for cap in session.captures(pass_name):
        if not session.has(BACKGROUND, cap.view):
            continue
        first = session.read_frame(session.background(cap.view))
        views[str(cap.view)] = compare_views(first, session.read_frame(cap), config)
    drifts = [v["drift_m"] for v in views.values() if v.get("drift_m") is not None]
    drift = float(np.median(drifts)) if drifts else None
    beyond = drift is not None and drift > config.bound_m
    position = background_position(pass_name)
    earlier = [background_position(p) for p in session.background_passes()]
    since = max([p for p in earlier if p < position], default=0)
    marked = [round_pass(r) for r in range(since, position)] if beyond else []
    return session.append_event(
        "drift",
        **{"pass": pass_name},
        compared_with=BACKGROUND,
        views=views,
        drift_m=drift,
        bound_m=config.bound_m,
        beyond=beyond,
        marked_rounds=marked,
    )


def describe(event: dict[str, Any]) -> str:
    """One line for the operator."""
    d = event["drift_m"]
    if d is None:
        return f"drift check {event['pass']}: no figure (too few depth points)"
    line = (
        f"drift check {event['pass']}: the workcell moved {d * 1000:.1f} mm since the "
        f"background pass (bound {event['bound_m'] * 1000:.1f} mm)"
    )
    if event["beyond"]:
        line += f"; {', '.join(event['marked_rounds']) or 'no rounds'} marked, labeled against it"
    return line
