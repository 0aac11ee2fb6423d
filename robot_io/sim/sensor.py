"""A RealSense-like RGB-D sensor model applied to a ray-cast `Render`, vectorized and seeded.

Depth: holes along depth edges (where the exact depth of neighbouring pixels jumps), no
return on black materials, what lies behind (or nothing) through transparent ones, holes
and outliers in strong specular highlights, Gaussian noise whose sigma grows with the
square of the range (`depth_sigma_m` at 0.5 m, times `depth_noise_scale`), random dropout,
and a valid range [min_range, max_range] (0 outside). Color: a slight optical blur and
Gaussian noise. Lighting and exposure changes between passes belong to the world's light
(`SimWorld.begin_pass`), so they remain when the sensor model is off.

Random numbers come from tables drawn once from the seed and read at a random offset per
frame: a frame costs a few milliseconds, not the 10 ms that drawing 1.2 M normals takes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from robot_io.sim.objects import DEPTH_NONE, DEPTH_SPECULAR, DEPTH_TRANSPARENT, MATERIALS
from robot_io.sim.world import Render


@dataclass
class SensorParams:
    """Sensor model options (meters, 8-bit color levels).

    depth_sigma_m: depth noise sigma at 0.5 m (grows with range squared); depth_noise_scale
    multiplies it. edge_jump_m (+ edge_jump_rel * depth): a neighbour differing by more is a
    depth edge; edge_hole_prob: share of edge-band pixels (1 px on each side, dilated) that
    lose their depth. specular_threshold: highlight intensity above which depth goes bad;
    specular_outlier_prob: share of those given a wrong (farther) depth instead of a hole.
    transparent_return_prob: share of transparent pixels that report what lies behind
    (the others: no return). dropout: random isolated holes. color_sigma: Gaussian color
    noise; blur_sigma: optical blur (0 = none).
    """

    depth_sigma_m: float = 0.001
    depth_noise_scale: float = 1.0
    min_range: float = 0.2
    max_range: float = 1.2
    edge_jump_m: float = 0.01
    edge_jump_rel: float = 0.02
    edge_hole_prob: float = 0.7
    specular_threshold: float = 0.45
    specular_outlier_prob: float = 0.3
    transparent_return_prob: float = 0.6
    dropout: float = 0.003
    color_sigma: float = 2.0
    blur_sigma: float = 0.6


_DEPTH_MODE = np.array([m.depth for m in MATERIALS.values()], np.uint8)


class SensorModel:
    """Turns a `Render` into what the camera reports: (color uint8 (H, W, 3), depth float32)."""

    def __init__(self, params: SensorParams, width: int, height: int, seed: int = 0) -> None:
        self.params = params
        self.width, self.height = width, height
        self.rng = np.random.default_rng([seed, 0x5E5])
        n = width * height
        self._normal = self.rng.standard_normal(8 * n, dtype=np.float32)
        self._uniform = self.rng.random(4 * n, dtype=np.float32)

    def _normals(self, count: int) -> np.ndarray:
        o = int(self.rng.integers(0, len(self._normal) - count))
        return self._normal[o : o + count]

    def _uniforms(self, count: int) -> np.ndarray:
        o = int(self.rng.integers(0, len(self._uniform) - count))
        return self._uniform[o : o + count]

    def depth(self, r: Render) -> np.ndarray:
        """(H, W) float32 measured depth in meters, 0 = no return."""
        p = self.params
        H, W = r.depth.shape
        exact = r.depth
        z = exact.copy()
        flat = z.ravel()
        # edges: exact depth jumps between neighbours (including to "no hit")
        thr = p.edge_jump_m + p.edge_jump_rel * exact
        edge = np.zeros((H, W), np.uint8)
        jx = np.abs(exact[:, 1:] - exact[:, :-1]) > np.minimum(thr[:, 1:], thr[:, :-1])
        jy = np.abs(exact[1:] - exact[:-1]) > np.minimum(thr[1:], thr[:-1])
        edge[:, 1:] |= jx
        edge[:, :-1] |= jx
        edge[1:] |= jy
        edge[:-1] |= jy
        edge = cv2.dilate(edge, np.ones((2, 2), np.uint8))
        u = self._uniforms(H * W).reshape(H, W)
        z[(edge > 0) & (u < p.edge_hole_prob)] = 0.0
        # materials
        mode = _DEPTH_MODE.take(r.material)
        z[mode == DEPTH_NONE] = 0.0
        if len(r.behind_idx):
            keep = self._uniforms(len(r.behind_idx)) < p.transparent_return_prob
            flat[r.behind_idx] = np.where(keep, r.behind_depth, 0.0)
        if len(r.highlight_idx):
            bad = r.highlight > p.specular_threshold
            bad &= mode.ravel()[r.highlight_idx] == DEPTH_SPECULAR
            idx = r.highlight_idx[bad]
            if len(idx):
                uu = self._uniforms(len(idx))
                wrong = flat[idx] * (1.0 + 0.05 + 0.25 * uu)  # a reflection: farther away
                flat[idx] = np.where(uu < p.specular_outlier_prob, wrong, 0.0)
        # range-dependent noise (sigma ~ z^2), then random dropout and the valid range
        sigma = np.float32(p.depth_sigma_m * p.depth_noise_scale / 0.25)
        z += (z * z) * sigma * self._normals(H * W).reshape(H, W)
        z[u > 1.0 - p.dropout] = 0.0
        z[(z < p.min_range) | (z > p.max_range)] = 0.0
        return z

    def color(self, r: Render) -> np.ndarray:
        """(H, W, 3) uint8 RGB: blur, noise, clip."""
        p = self.params
        c = r.color
        if p.blur_sigma > 0:
            c = cv2.GaussianBlur(c, (3, 3), p.blur_sigma)
        c += np.float32(p.color_sigma) * self._normals(c.size).reshape(c.shape)
        np.clip(c, 0, 255, out=c)
        return c.astype(np.uint8)


def exact_color(r: Render) -> np.ndarray:
    """The rendered color without sensor noise, as uint8."""
    return np.clip(r.color, 0, 255).astype(np.uint8)


__all__ = ["DEPTH_TRANSPARENT", "SensorModel", "SensorParams", "exact_color"]
