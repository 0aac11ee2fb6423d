"""The region of interest: the image pixels through which the workcell interior can be seen.
Only what lies inside the interior can be foreground."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from labeler.background import BackgroundModel
from robot_io.poses import invert


def project_roi(
    model: BackgroundModel, T_world_camera: np.ndarray, K: Any, T_corr: np.ndarray
) -> np.ndarray | None:
    """(H, W) bool: the image of the keep box (convex hull of its projected corners), or
    None when a corner is behind the camera (then no ROI restriction)."""
    lo, hi = model.keep_box
    corners = np.array(
        [[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    T = invert(T_world_camera) @ model.T_world_workcell @ invert(T_corr)
    c = (T @ corners.T).T[:, :3]
    if np.any(c[:, 2] <= 0.01):
        return None
    uv = np.clip(K.project(c), -1e4, 1e4).astype(np.int32)
    hull = cv2.convexHull(uv)
    roi = np.zeros((K.height, K.width), np.uint8)
    cv2.fillConvexPoly(roi, hull, 1)
    return roi > 0
