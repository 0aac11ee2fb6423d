"""IR projector shadows: no depth where the projector cannot see the surface.

An active depth camera measures only what its IR projector lights (structured light:
F200/SR300) or what both of its imagers see (active stereo: D400, depth in the left
imager's frame, the second imager ~50 mm to its right). The projector (second imager) sits
beside the color camera the depth is registered to, so the surface just beside a depth edge,
on the side away from it, is in its shadow: a one-sided band of holes whose width is
f * b * (1/z_near - 1/z_far) pixels (b = 40 mm, f = 615 px: 10 px beside an object top at
0.45 m over a floor at 0.55 m, 26 px beside a box edge at 0.4 m before a back wall at 0.7 m).
`offset_m` > 0 puts the projector on the camera's +x side (the D400's layout: holes on the
left of near things); < 0 on its -x side.

The visibility is exact: a ray from each candidate pixel's surface point to the projector
is cast against the opaque scene (`SimWorld.segments_blocked`; clear objects let IR
through). Candidates come from the exact depth image (robot_io.projector: some pixel
further along the row, toward the projector, lies in front of the pixel's segment to it).
Occluders outside the camera's view (beyond the image's edge) are not seen this way; next
to a camera nothing is there.

An active stereo camera loses one more strip (`second_imager_band`): along the image side
away from its second imager, a surface at z falls outside that imager's view within
f * offset / z pixels of the edge (the D400's invalid band on the left of every depth
image: 49 px at 0.5 m for a 40 mm baseline at f = 615 px, wider for nearer surfaces).
"""

from __future__ import annotations

import numpy as np

from robot_io.projector import projector_candidates
from robot_io.sim.world import Render, SimWorld, _camera_dirs
from robot_io.types import Intrinsics


def projector_shadow(
    world: SimWorld, T_world_camera: np.ndarray, K: Intrinsics, r: Render, offset_m: float
) -> np.ndarray:
    """(H, W) bool: pixels of render `r` (taken from T_world_camera with intrinsics K) whose
    surface the projector at (offset_m, 0, 0) in the camera frame does not see."""
    H, W = r.depth.shape
    shadow = np.zeros(H * W, bool)
    if offset_m == 0:
        return shadow.reshape(H, W)
    rays = _camera_dirs(K).reshape(-1, 3)  # cached, z = 1
    cand = projector_candidates(rays[:, 0].reshape(H, W), r.depth, offset_m, K.fx).ravel()
    cand[r.behind_idx] = False  # clear first surfaces: the depth is what lies behind
    idx = np.flatnonzero(cand)
    if not len(idx):
        return shadow.reshape(H, W)
    P = rays[idx].astype(np.float64) * r.depth.ravel()[idx, None].astype(np.float64)
    proj = np.array([offset_m, 0.0, 0.0])
    d = proj - P
    start = P + 1e-4 * d / np.linalg.norm(d, axis=1, keepdims=True)  # off its own surface
    blocked = world.segments_blocked(T_world_camera, start, np.broadcast_to(proj, P.shape))
    shadow[idx[blocked]] = True
    return shadow.reshape(H, W)


def second_imager_band(depth: np.ndarray, K: Intrinsics, offset_m: float) -> np.ndarray:
    """(H, W) bool: pixels with depth (z, m) whose surface point the second imager at
    (offset_m, 0, 0) in the camera frame, with the same lens and image size, sees outside
    its image: u - f * offset / z < -0.5 (offset > 0, a band on the left), or beyond the
    last column (offset < 0, on the right)."""
    H, W = depth.shape
    if offset_m == 0:
        return np.zeros((H, W), bool)
    u = np.arange(W, dtype=np.float64)[None, :]
    with np.errstate(divide="ignore"):
        u2 = u - K.fx * offset_m / np.where(depth > 0, depth, np.inf)
    return (depth > 0) & ((u2 < -0.5) | (u2 > W - 0.5))
