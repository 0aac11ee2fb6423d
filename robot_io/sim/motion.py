"""A capture taken while the arm still settles: motion during the exposure.

The collector reads the camera as soon as the arm reports it has arrived, but the arm rings
on for a moment (robot_io.sim.arm: `settle_m`), so the camera moves during the exposure:
the color is smeared along the image motion (a few pixels), and the depth is a mix of what
the pixel saw during the exposure: at depth edges it reports the mean of near and far (a
"flying pixel") or, where the correlation fails, nothing.

The frame is rendered once, at the mid-exposure pose (the ground truth is the mask there).
From its exact depth every pixel's point is moved into the camera at the start and at the
end of the exposure and projected (pinhole: the few-pixel flow hardly changes under the
lens distortion; at every FLOW_STEP-th pixel, interpolated), giving two flow fields; the
sub-exposure images in between are the mid image warped back along piecewise-linear
fractions of them (`SAMPLES` in all), and their mean is the blurred color. Depth: where
what a pixel sees at the exposure's start, middle and end differs by more than the
sensor's edge-jump threshold, or some of it is nothing, the pixel gets the mean of those
with probability 1 - `hole_prob`, else no depth.
"""

from __future__ import annotations

import dataclasses
from functools import cache

import cv2
import numpy as np

from robot_io.poses import invert
from robot_io.sim.world import Render, _camera_dirs
from robot_io.types import Intrinsics

SAMPLES = 5  # sub-exposure images, the mid-exposure one included
SKY_DEPTH = 10.0  # m: pixels that see nothing move like points far away
FLOW_STEP = 4  # the flow is smooth: computed at every 4th pixel, interpolated


@cache
def _grids(K: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates u, v (H, W) float32, and the coarse grid's (h, w, 3) ray
    directions (z = 1) with their pinhole pixels (2, h, w)."""
    H, W = K.height, K.width
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    k = FLOW_STEP
    rays = np.ascontiguousarray(_camera_dirs(K).reshape(H, W, 3)[k // 2 :: k, k // 2 :: k])
    pix = np.stack([K.fx * rays[..., 0] + K.cx, K.fy * rays[..., 1] + K.cy])
    return u, v, rays, pix.astype(np.float32)


def _flow(r: Render, K: Intrinsics, T_mid_to_k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 u and v pixel motion of each pixel's mid-exposure point into camera k."""
    H, W = r.depth.shape
    _, _, rays, pix = _grids(K)
    k = FLOW_STEP
    z = r.depth[k // 2 :: k, k // 2 :: k]
    P = rays * np.where(z > 0, z, np.float32(SKY_DEPTH))[..., None]
    Q = cv2.transform(P, T_mid_to_k[:3].astype(np.float32))
    fu = K.fx * Q[..., 0] / Q[..., 2] + K.cx - pix[0]
    fv = K.fy * Q[..., 1] / Q[..., 2] + K.cy - pix[1]
    # coarse sample (i, j) sits at pixel (k j + k // 2, k i + k // 2)
    M = np.float32([[1.0 / k, 0.0, -(k // 2) / k], [0.0, 1.0 / k, -(k // 2) / k]])
    flags, border = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, cv2.BORDER_REPLICATE
    return tuple(cv2.warpAffine(f, M, (W, H), flags=flags, borderMode=border) for f in (fu, fv))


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
    u, v, _, _ = _grids(K)
    acc = r.color.astype(np.uint16)
    zmin, zmax, zsum = r.depth.copy(), r.depth.copy(), r.depth.copy()
    seen = (r.depth > 0).astype(np.uint8)
    half = (SAMPLES - 1) // 2
    for T in (T_start, T_end):
        fu, fv = _flow(r, K, invert(T) @ T_mid)
        for k in range(1, half + 1):
            s = np.float32(k / half)
            mx, my = cv2.scaleAdd(fu, -s, u), cv2.scaleAdd(fv, -s, v)
            c = cv2.remap(r.color, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            cv2.add(acc, c, dst=acc, dtype=cv2.CV_16U)
            if k < half:
                continue  # depth: the exposure's ends bound what a pixel saw
            z = cv2.remap(r.depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
            cv2.min(zmin, z, dst=zmin)
            cv2.max(zmax, z, dst=zmax)
            cv2.add(zsum, z, dst=zsum)
            seen += z > 0
    color = cv2.convertScaleAbs(acc, alpha=1.0 / SAMPLES)
    mean = zsum / np.maximum(seen, 1).astype(np.float32)
    mixed = cv2.scaleAdd(zmax, -jump_rel, zmax - zmin) > jump_m
    mixed |= (seen > 0) & (seen < 3)
    depth = r.depth.copy()
    np.copyto(depth, mean, where=mixed)
    depth[mixed & (rng.random((H, W), dtype=np.float32) < hole_prob)] = 0.0
    return dataclasses.replace(r, color=color, depth=depth)
