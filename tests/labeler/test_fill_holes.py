"""labeler.fuse.fill_holes against SciPy's binary_fill_holes (the same rule: background
4-connected, what does not reach the border is a hole) on random masks with holes."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from labeler.fuse import fill_holes


def _random_mask(rng: np.random.Generator) -> np.ndarray:
    h, w = rng.integers(5, 120, 2)
    m = rng.random((h, w)) < rng.uniform(0.2, 0.9)
    return ndimage.binary_closing(m, iterations=int(rng.integers(0, 3))) if m.any() else m


def test_fill_holes_matches_scipy_on_random_masks():
    rng = np.random.default_rng(7)
    filled = 0
    for _ in range(300):
        m = _random_mask(rng)
        if m[:, 0].all() and m[:, -1].all() and m[0].all() and m[-1].all():
            continue  # a mask round the whole border: below
        want = ndimage.binary_fill_holes(m)
        got = fill_holes(m)
        assert got.dtype == bool and np.array_equal(got, want)
        filled += int(want.sum() > m.sum())
    assert filled > 50  # the masks did have holes


def test_a_mask_round_the_whole_border():
    ring = np.ones((20, 30), bool)
    ring[5:15, 5:25] = False  # one enclosed region: taken for the background, kept
    assert np.array_equal(fill_holes(ring), ring)
    two = ring.copy()
    two[5:15, 15] = True  # two enclosed regions: both filled
    assert fill_holes(two).all()
    assert fill_holes(np.zeros((0, 4), bool)).shape == (0, 4)
