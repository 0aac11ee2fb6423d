"""Point clouds of a session's background pass, one per view, in the world frame.

What the calibration checks work on (the registered workcell pose, the background spread):
every background frame's valid depth back-projected with the session's intrinsics
(distortion removed) and placed in the world with the capture's T_world_camera.
"""

from __future__ import annotations

import numpy as np

from datasets.errors import SessionError
from datasets.session import BACKGROUND, Session


def background_clouds(session: Session, stride: int = 2) -> tuple[list[int], list[np.ndarray]]:
    """(view ids, one (N, 3) float64 world-frame cloud per background view), from every
    `stride`-th pixel of every `stride`-th row."""
    captures = session.captures(BACKGROUND)
    if not captures:
        raise SessionError(
            f"{session.path}: no background frames; collect the background pass first"
        )
    xy = session.intrinsics.normalized()[::stride, ::stride]
    views, clouds = [], []
    for c in captures:
        frame = session.read_frame(c)
        d = frame.depth[::stride, ::stride].astype(np.float64)
        ok = d > 0
        z = d[ok]
        pts = np.column_stack([xy[..., 0][ok] * z, xy[..., 1][ok] * z, z])
        T = c.T_world_camera
        views.append(c.view)
        clouds.append(pts @ T[:3, :3].T + T[:3, 3])
    return views, clouds
