"""COCO instances: the RLE of each object equals pycocotools' own encoding of its binary
mask (the straightforward (H, W, 1) Fortran array), and decodes back to that mask."""

from __future__ import annotations

import numpy as np
from pycocotools import mask as mask_utils

from datasets.exporters.coco import instances


def test_instances_match_pycocotools_on_random_masks():
    rng = np.random.default_rng(7)
    for _ in range(10):
        mask = np.zeros((48, 64), np.uint8)
        for k in range(1, 4):
            y, x = rng.integers(0, 40), rng.integers(0, 56)
            mask[y : y + rng.integers(1, 20), x : x + rng.integers(1, 20)] = k
        mask[rng.random(mask.shape) < 0.02] = 2
        objects = [{"value": v, "id": 10 + v} for v in (1, 2, 3, 9)]  # 9: not in the mask
        got = instances(mask, objects)
        for o, inst in zip(objects, got, strict=True):
            binary = (mask == o["value"]).astype(np.uint8)
            want = mask_utils.encode(np.asfortranarray(binary[:, :, None]))[0]
            assert inst["object"] is o
            assert inst["rle"]["counts"] == want["counts"].decode("ascii")
            assert inst["rle"]["size"] == [48, 64]
            assert np.array_equal(mask_utils.decode(inst["rle"]), binary)
            assert inst["area"] == int(binary.sum())
            if inst["area"]:
                ys, xs = np.nonzero(binary)
                assert inst["bbox"] == [xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1]
            else:
                assert inst["bbox"] == [-1, -1, -1, -1]


def test_instances_match_pycocotools_at_the_edges():
    """Runs that start on the first pixel, end on the last (no trailing zeros), cover the
    whole image, or are one pixel; a 1x1 image; a real-size label map."""
    corners = np.zeros((6, 6), np.uint8)
    corners[0, 0] = corners[-1, -1] = 1
    corners[2:4, 2:4] = 2
    cases = [
        corners,
        np.zeros((4, 5), np.uint8),
        np.full((4, 5), 3, np.uint8),
        np.ones((1, 1), np.uint8),
        np.random.default_rng(1).integers(0, 4, (7, 9)).astype(np.uint8),
        np.random.default_rng(2).integers(0, 3, (480, 640)).astype(np.uint8),
    ]
    for mask in cases:
        objects = [{"value": v} for v in range(5)]  # 0 too: any value may be asked for
        for o, inst in zip(objects, instances(mask, objects), strict=True):
            binary = np.asfortranarray((mask == o["value"]).astype(np.uint8)[:, :, None])
            want = mask_utils.encode(binary)[0]
            assert inst["rle"]["counts"] == want["counts"].decode("ascii"), (mask.shape, o)
            assert inst["area"] == int(binary.sum())
