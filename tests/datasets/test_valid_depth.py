"""label.json's valid-depth counts: each mask value's pixels with a depth return, trusted only
for the mask.png bytes they were counted on."""

from __future__ import annotations

import numpy as np
import pytest

from datasets.labels import valid_depth_counts, valid_depth_record
from datasets.png import encode_png


@pytest.mark.parametrize("seed", range(4))
def test_the_counts_are_the_depth_images_counts(seed):
    rng = np.random.default_rng(seed)
    mask = np.zeros((48, 64), np.uint8)
    for value in range(1, 4):  # boxes of three objects, one of them on the image's corner
        x, y = (0, 0) if value == 3 else (rng.integers(0, 50), rng.integers(0, 34))
        mask[y : y + rng.integers(3, 14), x : x + rng.integers(3, 14)] = value
    depth = rng.random(mask.shape).astype(np.float32)
    depth[rng.random(mask.shape) < 0.3] = 0.0
    data = encode_png(mask)
    counts = valid_depth_counts({"valid_depth": valid_depth_record(data, mask, depth)}, data)
    want = np.bincount(mask[depth > 0], minlength=256)
    assert counts is not None and np.array_equal(counts[1:], want[1:])


def test_an_empty_mask_counts_nothing_and_other_bytes_are_not_vouched_for():
    mask = np.zeros((8, 8), np.uint8)
    depth = np.ones((8, 8), np.float32)
    data = encode_png(mask)
    rec = valid_depth_record(data, mask, depth)
    assert rec["pixels"] == {}
    assert not valid_depth_counts({"valid_depth": rec}, data)[1:].any()
    mask[2, 2] = 1
    assert valid_depth_counts({"valid_depth": rec}, encode_png(mask)) is None  # stale
    assert valid_depth_counts({}, data) is None  # an older label.json: no record
