"""A capture taken while the arm still settles: motion during the exposure.

The collector reads the camera as soon as the arm reports it has arrived, but the arm rings
on for a moment (robot_io.sim.arm: `settle_m`), so the camera moves during the exposure:
the color is smeared along the image motion (a few pixels), and the depth is a mix of what
the pixel saw during the exposure: at depth edges it reports the mean of near and far (a
"flying pixel") or, where the correlation fails, nothing.

The frame is rendered once, at the mid-exposure pose (the ground truth is the mask there).
From its exact depth every pixel's point is moved into the camera at the start and at the
end of the exposure and projected (pinhole: the few-pixel flow hardly changes under the
lens distortion), giving two flow fields; the sub-exposure images in between are the mid
image warped back along piecewise-linear fractions of them (`SAMPLES` in all), and their
mean is the blurred color. Depth: where the samples of a pixel differ by more than the
sensor's edge-jump threshold, or some see nothing, the pixel gets the samples' mean with
probability 1 - `hole_prob`, else no depth.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from robot_io.poses import invert
from robot_io.sim.world import Render, _camera_dirs
from robot_io.types import Intrinsics

SAMPLES = 5  # sub-exposure images, the mid-exposure one included
SKY_DEPTH = 10.0  # m: pixels that see nothing move like points far away


def _flow(P: np.ndarray, T_mid_to_k: np.ndarray, K: Intrinsics, u0: np.ndarray, v0: np.ndarray):
    """(2, H, W) float32 pixel motion of (H, W, 3) mid-camera points P into camera k."""
    Q = cv2.transform(P, T_mid_to_k[:3].astype(np.float32))
    z = Q[..., 2]
    return (K.fx * Q[..., 0] / z + K.cx - u0, K.fy * Q[..., 1] / z + K.cy - v0)


def settle_blur(
    r: Render,
    K: Intrinsics,
    T_mid: np.ndarray,
    T_start: np.ndarray,
    T_end: np.ndarray,
    rng: np.random.Generator,
    jump_m: float = 0.01,
    jump_rel: float = 0.02,
    hole_prob: float = 0.5,
) -> Render:
    """`r` (rendered at the (4, 4) camera pose T_mid) as seen by a camera moving from T_start
    to T_end (T_world_camera poses) during the exposure: blurred color, mixed/holed depth;
    instance, material and the rest stay the mid-exposure ones."""
    H, W = r.depth.shape
    rays = _camera_dirs(K).reshape(H, W, 3)
    z = np.where(r.depth > 0, r.depth, np.float32(SKY_DEPTH))
    P = rays * z[..., None]
    u0 = K.fx * rays[..., 0] + K.cx
    v0 = K.fy * rays[..., 1] + K.cy
    flows = [_flow(P, invert(T) @ T_mid, K, u0, v0) for T in (T_start, T_end)]
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    acc = r.color.astype(np.float32)
    depths = [r.depth]
    half = (SAMPLES - 1) // 2
    for flow in flows:
        for k in range(1, half + 1):
            s = np.float32(k / half)
            mx, my = u - s * flow[0], v - s * flow[1]
            acc += cv2.remap(r.color, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            depths.append(
                cv2.remap(r.depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
            )
    color = np.clip(acc / np.float32(len(depths)) + 0.5, 0, 255).astype(np.uint8)
    stack = np.stack(depths)
    zmax, zmin = stack.max(axis=0), stack.min(axis=0)
    seen = (stack > 0).sum(axis=0)
    mean = stack.sum(axis=0) / np.maximum(seen, 1)
    mixed = (zmax - zmin > jump_m + jump_rel * zmax) | ((seen > 0) & (seen < len(depths)))
    depth = r.depth.copy()
    holes = mixed & (rng.random((H, W), dtype=np.float32) < hole_prob)
    np.copyto(depth, mean.astype(np.float32), where=mixed)
    depth[holes] = 0.0
    return dataclasses.replace(r, color=color, depth=depth)
