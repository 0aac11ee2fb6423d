"""The geometry of an active depth sensor's projector, read off a depth image.

A structured-light camera (F200, SR300) measures only what its IR projector lights; an
active stereo camera (D400) only what both imagers see. The projector (the second imager)
sits beside the camera the depth is registered to, along its x axis, `offset_m` metres
(> 0: on the camera's +x side, the D400's layout). The surface just beside a depth edge, on
the side away from the projector, is then in its shadow: a one-sided band of holes
f * offset * (1/z_near - 1/z_far) pixels wide.

With the projector along x, the segment from a pixel's surface point to the projector
projects onto the pixel's own image row (in normalized coordinates). If something blocks
it, the depth image somewhere along that row, toward the projector, lies in front of the
segment: some pixel there has a projector coordinate x - offset / z at or beyond the
pixel's own. The simulator casts exact rays from these candidates (robot_io.sim.projector);
the labeler takes them as the shadow of what the frame shows (labeler.projector_shadows).
"""

from __future__ import annotations

import cv2
import numpy as np

_KERNEL3 = np.ones((3, 3), np.uint8)


def projector_candidates(xn: np.ndarray, depth: np.ndarray, offset_m: float, fx: float):
    """(H, W) bool: pixels whose segment to the projector may be blocked by a surface of the
    depth image, grown by one pixel. xn: (H, W) normalized x of every pixel; depth: (H, W)
    z-depth (0 = nothing there)."""
    valid = depth > 0
    with np.errstate(divide="ignore"):
        xp = np.where(valid, xn - np.float32(offset_m) / depth, xn).astype(np.float32)
    margin = np.float32(0.5 / fx)
    if offset_m > 0:  # blocked iff some u' > u has xp(u') <= xp(u)
        run = np.minimum.accumulate(xp[:, ::-1], axis=1)[:, ::-1]
        nxt = np.full_like(xp, np.inf)
        nxt[:, :-1] = run[:, 1:]
        cand = nxt <= xp + margin
    else:  # blocked iff some u' < u has xp(u') >= xp(u)
        run = np.maximum.accumulate(xp, axis=1)
        prv = np.full_like(xp, -np.inf)
        prv[:, 1:] = run[:, :-1]
        cand = prv >= xp - margin
    cand &= valid
    return cv2.dilate(cand.view(np.uint8), _KERNEL3).view(bool) & valid
