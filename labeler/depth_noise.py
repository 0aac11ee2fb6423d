"""The depth noise of a frame against its background frame, measured where only noise can be:
on the far side of the difference. Placed objects only ever bring depth nearer, so where the
frame reads farther than the background (beyond the difference's mode) there is the
sensor's noise alone, however much of the view the objects fill.

- `far_side_noise`: b of sigma(z) = b z^2 for the whole view.
- `local_noise_map`: b per pixel where a region's own noise is well above the view's. A
  sensor re-reads some surfaces differently from one capture to the next (an SR300 read the
  far wall of the ARC tote 2-3 cm off, nearer in its middle and farther at its sides, once
  items filled its view): a change there is no object.
- `unchanged_depth`: the pixels whose depth did not change, told by that noise alone.
- `measured_noise`: the (a, b) of a frame and its map, as label_frame uses them
  (`noise_model`: the configured a and b, with b measured where it can be).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from labeler.config import LabelerConfig
from labeler.pipeline2d import median

# the map's regions: each spans this angle of the view (0.104 rad, 6 degrees: 64 px, a tenth
# of the width, of the 640 px views of the SR300 and of the simulator, fx 615-617), sampled
# about 320 px across, so that a view cut narrower or turned on its side maps the same
# surface with regions of the same size (a tenth of its width would shrink them: the ARC
# tote cut to columns 80-560 then left the far wall's re-read middle out of the map's reach);
# and the far-side samples a region needs for a figure of its own
REGION_RAD = 0.104
MIN_FAR_SAMPLES = 100
# a region's noise counts where it is this many times the view's: the spread of 100 samples
# is known to ~15 % (of noise correlated over blobs, less well), so a region twice as noisy
# is the sensor's, not the sampling's
LOCAL_EXCESS = 2.0
# ... and up to this many: a reading farther still is another surface, seen through a
# transparent object or in a shiny one (the simulator's bottle refracts its readings 16-250
# times the view's b beyond the background; the SR300's re-read far wall in the ARC pair
# lay 2-6 times it off). That is an object's evidence: nothing within a region of it is raised
SEEN_THROUGH = 10.0


def half_sample_mode(x: np.ndarray) -> float:
    """The densest point of a sample (Bickel's half-sample mode: the shortest interval that
    holds half of the values, again within it, down to 3): the noise peak of a difference
    that objects pull to one side, where a median drifts towards them."""
    x = np.sort(np.asarray(x).ravel())
    while x.size > 3:
        half = (x.size + 1) // 2
        i = int(np.argmin(x[half - 1 :] - x[: x.size - half + 1]))
        x = x[i : i + half]
    return float(x.mean()) if x.size else 0.0


def depth_difference_sample(
    depth: np.ndarray, bg_depth: np.ndarray, step: int
) -> tuple[np.ndarray | None, int]:
    """(frame - background depth) / z^2 on every step-th pixel where both have depth, and
    the sample's size (None with under 200 samples: too few to measure the noise on)."""
    d = depth[::step, ::step]
    e = bg_depth[::step, ::step]
    m = (d > 0) & (e > 0)
    n = int(np.count_nonzero(m))
    if n < 200:
        return None, n
    return (d[m] - e[m]) / (e[m] * e[m]), n


def far_side_spread(diff: np.ndarray) -> tuple[float, float, int]:
    """(mode, spread, samples) of a difference sample: the spread 1.4826 x the median of
    the values beyond the mode (of the samples at the mode itself, half count as beyond),
    from how many samples."""
    c = half_sample_mode(diff)
    far = diff[diff > c] - c
    ties = int(np.count_nonzero(diff == c)) // 2
    n = far.size + ties
    if n == 0:
        return c, 0.0, 0
    sample = np.concatenate([np.zeros(ties, far.dtype), far])
    return c, 1.4826 * median(sample, overwrite=True), n


def far_side_noise(
    depth: np.ndarray, bg_depth: np.ndarray, step: int = 7
) -> tuple[float, float, int]:
    """(b, mode, samples): b of sigma(z) = b z^2 of the frame's depth, from the far side of
    (frame - background) / z^2 about its mode, on a pixel subsample (the difference of two
    frames has sqrt(2) times one frame's noise). b 0 with under 100 far-side samples."""
    diff, n = depth_difference_sample(depth, bg_depth, step)
    if diff is None:
        return 0.0, 0.0, n
    c, s, n_far = far_side_spread(diff)
    return (s / np.sqrt(2.0) if n_far >= 100 else 0.0), c, n


def unchanged_depth(depth: np.ndarray, bg_depth: np.ndarray, step: int = 7) -> np.ndarray | None:
    """(H, W) bool: the pixels whose depth did not change against the background frame's,
    within 3 far-side spreads of the difference's mode. None with under 200 samples, or
    under 100 on the far side."""
    diff, _ = depth_difference_sample(depth, bg_depth, step)
    if diff is None:
        return None
    c, s, n_far = far_side_spread(diff)
    if n_far < 100:
        return None
    both = (depth > 0) & (bg_depth > 0)
    z2 = np.square(bg_depth)
    return both & (np.abs(depth - bg_depth - np.float32(c) * z2) < np.float32(3.0 * s) * z2)


def _regions(diff: np.ndarray, size: int) -> np.ndarray:
    """(gh, gw, size * size): the size x size regions of `diff`, padded with -1."""
    h, w = diff.shape
    gh, gw = -(-h // size), -(-w // size)
    pad = np.full((gh * size, gw * size), -1.0, np.float32)
    pad[:h, :w] = diff
    return pad.reshape(gh, size, gw, size).swapaxes(1, 2).reshape(gh, gw, size * size)


def _median_over(regions: np.ndarray, n: np.ndarray, limit: float) -> np.ndarray:
    """(gh, gw) bool: the regions whose median far-side value (the upper middle one of their
    n values > 0) exceeds `limit`, that is, at least n - n // 2 of them do (no sort)."""
    return np.count_nonzero(regions > np.float32(limit), axis=2) >= n - n // 2


def local_noise_map(
    depth: np.ndarray, bg_depth: np.ndarray, b: float, mode: float, fx: float
) -> np.ndarray | None:
    """(H, W) float32 b per pixel: the view's b, raised to a region's own far-side noise
    where that is over LOCAL_EXCESS times it, and so around such a region by one region's
    width (the nearer half of a surface read off has no far side to show it), except within
    a region of one seen through (over SEEN_THROUGH times). mode: of the view's difference
    (far_side_noise); fx: the focal length in pixels (the regions' size, REGION_RAD). None
    where no region is raised: b everywhere."""
    H, W = depth.shape
    if b <= 0:
        return None
    step = max(1, int(W / 320 + 0.5))
    d = depth[::step, ::step]
    e = bg_depth[::step, ::step]
    size = max(4, int(fx / step * REGION_RAD + 0.5))
    both = (d > 0) & (e > 0)
    z2 = np.square(e, where=both, out=np.ones_like(e))
    diff = np.where(both, (d - e) / z2 - np.float32(mode), np.float32(-1.0))
    regions = _regions(diff, size)
    n = np.count_nonzero(regions > 0, axis=2)
    enough = n >= MIN_FAR_SAMPLES
    to_far = np.sqrt(2.0) / 1.4826  # a spread in b's units -> the far-side median
    raised = enough & _median_over(regions, n, LOCAL_EXCESS * b * to_far)
    if not raised.any():  # the usual frame: no region needs a figure of its own
        return None
    k3 = np.ones((3, 3), np.uint8)
    seen_through = enough & _median_over(regions, n, SEEN_THROUGH * b * to_far)
    near_optics = cv2.dilate(seen_through.astype(np.uint8), k3) > 0
    raised &= ~near_optics
    if not raised.any():
        return None
    # the raised regions' own spread, from the upper middle of their far-side values
    rows = np.sort(regions[raised], axis=1)
    k = n[raised]
    at = np.minimum(rows.shape[1] - k + k // 2, rows.shape[1] - 1)
    grid = np.full(raised.shape, np.float32(b))
    grid[raised] = (
        np.float32(1.4826 / np.sqrt(2.0)) * np.take_along_axis(rows, at[:, None], 1)[:, 0]
    )
    grid = cv2.dilate(grid, k3)
    grid[near_optics] = np.float32(b)
    # each region's value at its centre, bilinear between
    gh, gw = grid.shape
    up = cv2.resize(grid, (gw * size * step, gh * size * step), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(up[:H, :W])


def noise_model(cfg: LabelerConfig, measured_b: float | None) -> tuple[float, float]:
    """(a, b) of the depth noise sigma(z) = a + b z^2: b measured when possible (never below
    half the configured value), else the configured value."""
    b = cfg.pipeline2d.depth_noise_b
    if measured_b is not None:
        b = max(measured_b, 0.5 * b)
    return cfg.pipeline2d.depth_noise_a, b


def measured_noise(
    depth: np.ndarray, bg_depths: tuple[np.ndarray, ...], fx: float, cfg: LabelerConfig
) -> tuple[tuple[float, float], np.ndarray | None]:
    """(a, b) of the depth noise, b measured against the (motion-compensated) background
    depth on the far side of the difference, and the (H, W) map of b where regions are
    noisier (local_noise_map; None: b everywhere). No bg_depths: the configured b.

    Several bg_depths (the background as it is and as the image registration resamples it,
    when that is not the identity): a misregistration only adds to the difference (under a
    camera a few mm off, the floor and walls seen at a slant read 1 cm off; an affine warp
    aligns the surface it fits, not the others), so b and each pixel's map take the lowest
    reading."""
    if not bg_depths:
        return noise_model(cfg, None), None
    readings = []
    for bg_depth in bg_depths:
        b, mode, _ = far_side_noise(depth, bg_depth)  # b 0: too few samples to measure
        noise = noise_model(cfg, b if b > 0 else None)
        readings.append((noise, local_noise_map(depth, bg_depth, noise[1], mode, fx)))
    if len(readings) == 1:
        return readings[0]
    noise = min((n for n, _ in readings), key=lambda n: n[1])
    if any(m is None for _, m in readings):  # one reading has no region above its b
        return noise, None
    m = functools.reduce(np.minimum, [each for _, each in readings])
    return noise, m if float(m.max()) > noise[1] else None
