"""A RealSense-like RGB-D sensor model applied to a ray-cast `Render`, vectorized and seeded.

Depth: holes along depth edges (where the exact depth within a 3x3 neighbourhood jumps),
no return on black materials, what lies behind (or nothing) through transparent ones,
holes and outliers in strong specular highlights, Gaussian noise whose sigma grows with the
square of the range (`depth_sigma_m` at 0.5 m, times `depth_noise_scale`), random dropout,
and a valid range [min_range, max_range] (0 outside). Color: a slight optical blur and
Gaussian noise. Lighting changes between passes belong to the world's light
(`SimWorld.begin_pass`), so they remain when the sensor model is off; the camera's own
exposure and white balance are `robot_io.sim.exposure`'s.

Stereo depth is worse than iid noise (both off by default):
- spatially correlated noise (`depth_correlated_sigma_m` at 0.5 m, growing with range
  squared like every disparity error): block matching over a correlation window and the
  sensor's own smoothing make neighbouring pixels err together; a smooth field with a
  correlation length of `depth_correlation_px`, drawn fresh every frame (at 40 px its
  autocorrelation is 0.93 at 8 px, 0.77 at 16 px, 0.36 at 32 px, 0 at 64 px). The real
  SR300 pair in ../shared/data/arc2017-suction shows it: its empty-tote floor at 0.77 m
  departs from a plane by 1.5 mm rms with a pixel-to-pixel correlation of 0.997 (0.79 at
  16 px, 0.73 at 32 px), and between its two frames the median depth of unchanged 60x80 px
  blocks differs by 1.5 mm rms at 0.5-0.8 m. The benchmark's 0.8 mm at 0.5 m (1.6 mm at
  0.7 m, 2 mm at 0.8 m) with its 0.6 mm planar bias (below, the longer-range part) gives
  1.2 mm rms for that block statistic over a shelf-bin view at 0.4-0.8 m.
- a planar bias (`depth_bias_m`, sigma at 0.5 m): a small disparity offset and tilt across
  the image, as a slightly wrong stereo calibration or its thermal drift gives (depth
  error = z^2 / (f b) x disparity error): b0 + (bx x + by y) / 0.5 in normalized image
  coordinates (x, y), b0, bx, by ~ N(0, depth_bias_m) drawn per frame, so the tilt adds
  about +-bx at the image's side edges (x = +-0.52); all scaled by (z / 0.5)^2. At 0.6 mm
  that is 1-3 mm at 0.5-0.8 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from robot_io.sim.objects import DEPTH_NONE, DEPTH_SPECULAR, MATERIALS
from robot_io.sim.world import Render

_KERNEL3 = np.ones((3, 3), np.uint8)


@dataclass
class SensorParams:
    """Sensor model options (meters, 8-bit color levels).

    depth_sigma_m: depth noise sigma at 0.5 m (grows with range squared); depth_noise_scale
    multiplies it. edge_jump_m (+ edge_jump_rel * depth): a jump larger than this within a
    pixel's 3x3 neighbourhood makes it an edge pixel; edge_hole_prob: share of edge pixels
    that lose their depth. specular_threshold: highlight intensity above which depth goes
    bad on DEPTH_SPECULAR materials; specular_outlier_prob: share of those given a wrong
    (5-30 % farther, a reflection) depth instead of a hole. transparent_return_prob: share of
    transparent pixels that report what lies behind (the others: no return). dropout:
    random isolated holes. color_sigma: Gaussian color noise; blur_sigma: optical blur.
    depth_correlated_sigma_m: sigma at 0.5 m of the smooth per-frame depth noise field
    (grows with range squared), depth_correlation_px its correlation length (pixels);
    depth_bias_m: sigma at 0.5 m of the per-frame planar bias (see the module docstring).
    0 = off.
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
    depth_correlated_sigma_m: float = 0.0
    depth_correlation_px: float = 40.0
    depth_bias_m: float = 0.0

    def depth_sigma(self, z: np.ndarray | float) -> np.ndarray | float:
        """Depth noise sigma in meters at range z (meters)."""
        return self.depth_sigma_m * self.depth_noise_scale * (np.asarray(z) / 0.5) ** 2


_DEPTH_MODE = np.array([m.depth for m in MATERIALS.values()], np.uint8)
_NO_RETURN = _DEPTH_MODE == DEPTH_NONE


class SensorModel:
    """Turns a `Render` into what the camera reports: depth() and color()."""

    def __init__(self, params: SensorParams, width: int, height: int, seed: int = 0) -> None:
        self.params = params
        self.width, self.height = width, height
        self.rng = np.random.default_rng([seed, 0x5E5])
        n = width * height
        self._normal = self.rng.standard_normal(3 * n, dtype=np.float32)
        self._uniform = self.rng.random(3 * n, dtype=np.float32)
        self._scaled_normal = self._normal * np.float32(params.depth_sigma(1.0))
        noise = self.rng.normal(0.0, params.color_sigma, 6 * n)
        self._color_noise = np.clip(np.rint(noise), -127, 127).astype(np.int16)
        self._blur_kernel = cv2.getGaussianKernel(3, max(params.blur_sigma, 1e-3))
        # a smooth field with uniform marginals: blotchy (not salt-and-pepper) holes
        g = self.rng.standard_normal((height // 16 + 2, width // 16 + 2)).astype(np.float32)
        field = cv2.resize(g, (width, height), interpolation=cv2.INTER_CUBIC).ravel()
        self._blotch = np.empty(n, np.float32)
        self._blotch[np.argsort(field, kind="stable")] = (np.arange(n) + 0.5) / n
        self._xy: np.ndarray | None = None  # (2, H, W) normalized coordinates (planar bias)

    def smooth_error(self, xy: np.ndarray | None = None) -> np.ndarray | None:
        """(H, W) float32 correlated noise + planar bias of one frame, in meters at 0.5 m
        (scale by (z / 0.5)^2), or None when both are off. xy: (H, W, 2) normalized image
        coordinates (default: a pinhole with the principal point at the center)."""
        p = self.params
        if p.depth_correlated_sigma_m <= 0 and p.depth_bias_m <= 0:
            return None
        H, W = self.height, self.width
        out = np.zeros((H, W), np.float32)
        if p.depth_correlated_sigma_m > 0:
            # white noise on a grid of ~L/4 px cells, Gaussian-smoothed to a correlation
            # length of ~L, normalized, then interpolated to full resolution
            cell = max(p.depth_correlation_px / 4.0, 1.0)
            gh, gw = int(np.ceil(H / cell)) + 2, int(np.ceil(W / cell)) + 2
            g = self.rng.standard_normal((gh, gw), dtype=np.float32)
            g = cv2.GaussianBlur(g, (0, 0), 1.6, borderType=cv2.BORDER_REFLECT)
            g *= np.float32(p.depth_correlated_sigma_m / max(float(g.std()), 1e-9))
            out += cv2.resize(g, (W, H), interpolation=cv2.INTER_LINEAR)
        if p.depth_bias_m > 0:
            if xy is None:
                if self._xy is None:
                    f = 615.0 * W / 640.0
                    u, v = np.meshgrid(
                        np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32)
                    )
                    self._xy = np.stack([(u - (W - 1) / 2) / f, (v - (H - 1) / 2) / f], axis=-1)
                xy = self._xy
            b0, bx, by = self.rng.normal(0.0, p.depth_bias_m, 3)
            out += np.float32(b0)
            out += np.float32(bx / 0.5) * xy[..., 0] + np.float32(by / 0.5) * xy[..., 1]
        return out

    def _slice(self, table: np.ndarray, count: int) -> np.ndarray:
        o = int(self.rng.integers(0, len(table) - count + 1))
        return table[o : o + count]

    def depth(self, r: Render, xy: np.ndarray | None = None) -> np.ndarray:
        """(H, W) float32 measured depth in meters, 0 = no return. xy: (H, W, 2) normalized
        image coordinates of the camera (for the planar bias's tilt)."""
        p = self.params
        H, W = r.depth.shape
        exact = r.depth
        # edges: the exact depth jumps inside the 3x3 neighbourhood (also to "no hit")
        jump = cv2.morphologyEx(exact, cv2.MORPH_GRADIENT, _KERNEL3)
        u = self._slice(self._uniform, H * W).reshape(H, W)
        bad = cv2.scaleAdd(exact, -p.edge_jump_rel, jump) > p.edge_jump_m
        bad &= u < p.edge_hole_prob
        bad |= u > 1.0 - p.dropout
        bad |= _NO_RETURN.take(r.material)
        z = exact * exact  # exact + sigma(exact) * N(0, 1), sigma ~ exact^2
        noise = self._slice(self._scaled_normal, H * W).reshape(H, W)
        smooth = self.smooth_error(xy)
        if smooth is not None:  # meters at 0.5 m -> per z^2 (the iid table is sigma at 1 m)
            noise = noise + smooth * np.float32(4.0)
        z *= noise
        z += exact
        np.copyto(z, 0.0, where=bad)
        flat = z.ravel()
        o = int(self.rng.integers(0, H * W))
        if len(r.behind_idx):  # transparent: what lies behind, or nothing (in blotches)
            keep = self._blotch.take((r.behind_idx + o) % (H * W)) < p.transparent_return_prob
            zb = r.behind_depth
            noisy = zb + p.depth_sigma(zb) * self._slice(self._normal, len(zb))
            flat[r.behind_idx] = np.where(keep & (zb > 0), noisy, 0.0)
        if len(r.highlight_idx):  # strong highlights on specular materials
            sel = r.highlight > p.specular_threshold
            sel &= _DEPTH_MODE[r.material.ravel()[r.highlight_idx]] == DEPTH_SPECULAR
            idx = r.highlight_idx[sel]
            if len(idx):
                uu = self._blotch.take((idx + o) % (H * W))
                wrong = flat[idx] * (1.05 + 0.25 * uu / max(p.specular_outlier_prob, 1e-6))
                flat[idx] = np.where(uu < p.specular_outlier_prob, wrong, 0.0)
        cv2.threshold(z, p.min_range, 0.0, cv2.THRESH_TOZERO, dst=z)  # z <= min -> 0
        cv2.threshold(z, p.max_range, 0.0, cv2.THRESH_TOZERO_INV, dst=z)  # z > max -> 0
        return z

    def color(self, r: Render, lut: np.ndarray | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB: slight blur, the exposure/white-balance table `lut` if given
        ((256, 1, 3), robot_io.sim.exposure), Gaussian noise, saturated."""
        p = self.params
        c = r.color
        if p.blur_sigma > 0:
            c = cv2.sepFilter2D(c, -1, self._blur_kernel, self._blur_kernel)
        if lut is not None:
            c = cv2.LUT(c, lut)
        noise = self._slice(self._color_noise, c.size).reshape(c.shape)
        return cv2.add(c, noise, dtype=cv2.CV_8U)
