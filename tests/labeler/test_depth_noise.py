"""The depth noise the 2D pipeline's 5x5 median keeps, measured on the view
(labeler.pipeline2d.median_noise_factor), not assumed independent from pixel to pixel; the
pixels whose depth did not change, told by the noise alone (unchanged_depth)."""

from __future__ import annotations

import cv2
import numpy as np

from labeler.pipeline2d import median_noise_factor, unchanged_depth


def _factor(diff: np.ndarray, calm: np.ndarray | None = None) -> float:
    diff = diff.astype(np.float32)
    med = cv2.medianBlur(diff, 5)
    den = np.full(diff.shape, 25.0, np.float32)
    z = np.full(diff.shape, 0.6, np.float32)
    return median_noise_factor(
        diff, med, den, z, np.ones(diff.shape, bool) if calm is None else calm
    )


def test_independent_noise_keeps_the_factor_at_one_blobs_raise_it():
    rng = np.random.default_rng(1)
    iid = rng.normal(0, 0.001, (120, 160))
    assert _factor(iid) < 1.1
    # a stereo sensor's noise: blobs ~8 px wide over a little independent noise
    blobs = cv2.GaussianBlur(rng.normal(0, 1, (120, 160)).astype(np.float32), (0, 0), 4)
    blobs *= 0.001 / blobs.std()
    assert _factor(blobs + rng.normal(0, 0.0003, (120, 160))) > 2.5


def test_a_view_full_of_objects_measures_its_background_not_its_objects():
    rng = np.random.default_rng(2)
    diff = rng.normal(0, 0.001, (120, 160))
    yy, xx = np.mgrid[:120, :160]
    objects = (xx > 20) & (xx < 150) & (yy > 10)  # most of the view: smooth object surfaces
    diff[objects] += 0.03 + 0.0004 * xx[objects] + 0.0002 * yy[objects]
    assert _factor(diff, calm=~objects) < 1.1
    assert _factor(diff) > 2.5  # measured on everything, the objects' shape passes for noise


def test_unchanged_depth_finds_the_background_of_a_view_full_of_objects():
    """Three quarters of the view came nearer (objects 1-8 cm tall): the pixels whose depth
    did not change are found by the noise on the side objects never reach, as a symmetric
    spread (which the objects' heights would set) could not."""
    rng = np.random.default_rng(3)
    H, W = 240, 320
    bg = np.full((H, W), 0.6, np.float32)
    sigma = 0.004 * 0.6**2  # b = 0.004
    frame = bg + rng.normal(0, sigma, (H, W)).astype(np.float32)
    yy, xx = np.mgrid[:H, :W]
    objects = (xx > 40) & (yy > 20)  # 78 % of the view
    frame[objects] -= (0.01 + 0.07 * rng.random((H, W)).astype(np.float32))[objects]
    same = unchanged_depth(frame, bg)
    assert same is not None
    assert same[~objects].mean() > 0.97  # 3 spreads keep nearly all of the background ...
    assert same[objects].mean() < 0.01  # ... and none of the objects
    # a spread of the whole difference would take the objects' heights for noise
    spread = 1.4826 * np.median(np.abs((frame - bg) - np.median(frame - bg)))
    assert spread > 5 * sigma
