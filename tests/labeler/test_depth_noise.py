"""The depth noise the 2D pipeline's 5x5 median keeps, measured on the view
(labeler.pipeline2d.median_noise_factor), not assumed independent from pixel to pixel."""

from __future__ import annotations

import cv2
import numpy as np

from labeler.pipeline2d import median_noise_factor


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
