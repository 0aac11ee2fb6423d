"""Depth filled where there is none: the gaps of a background rendered from a point cloud
(labeler.prescanned.render_background, and its z-buffer), and the small holes of a
single background frame (labeler.background.fill_small_holes)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from datasets.png import read_png
from labeler.background import fill_small_holes
from labeler.prescanned import nearest_per_pixel, render_background
from robot_io.types import Intrinsics


def test_the_z_buffer_keeps_the_nearest_point_of_each_pixel_and_the_first_of_equals():
    rng = np.random.default_rng(3)
    pix = rng.integers(0, 500, 4000)
    z = rng.integers(1, 20, 4000).astype(np.float64)  # many ties
    got = nearest_per_pixel(pix, z, 500)
    want = []
    for p in np.unique(pix):
        members = np.flatnonzero(pix == p)
        want.append(members[np.argmin(z[members])])  # argmin: the first of equal minima
    assert np.array_equal(np.sort(got), np.sort(want))


def test_the_gap_fill_puts_a_sparse_splat_of_a_slanted_floor_at_the_floors_depth():
    # ~60,000 points scattered over the view of a floor that recedes from 0.5 to 0.8 m: the
    # render's grid at half resolution has about one point per cell, so ~45 % of its cells
    # are gaps between splatted points, as in a background model's view
    K = Intrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 639, 60000), rng.uniform(0, 479, 60000)
    z = 0.5 + 0.3 * v / 479
    pts = np.column_stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z])
    colors = np.full((len(pts), 3), 120, np.uint8)
    r = render_background(pts, colors, np.eye(4), K)
    seen = ~r.unseen
    assert seen.mean() > 0.95
    rows = np.broadcast_to(np.arange(480)[:, None], (480, 640))
    floor = 0.5 + 0.3 * rows / 479
    err = np.abs(r.depth - floor)[seen]
    # within 5 mm of the floor everywhere it is seen: the gaps hold the mean of the points
    # around them (Telea's inpainting of float depth gave -2.3 to 3.3 m there)
    assert np.percentile(err, 99.9) < 0.005, np.percentile(err, [50, 99, 99.9])
    assert np.all(r.color[seen] == 120)


def test_the_small_holes_of_a_real_background_take_the_depth_around_them():
    arc = Path(__file__).resolve().parents[1] / "data" / "arc2017-suction"
    depth = read_png(arc / "test-background.depth.png", "depth").astype(np.float32) * 1e-4
    hole = depth == 0
    out = fill_small_holes(depth)
    filled = hole & (out > 0)
    assert filled.sum() > 5000  # the SR300's holes along the tote's edges
    k = np.ones((17, 17), np.uint8)  # the fill reaches 6 px into a hole: 8 px around it
    lo = cv2.erode(np.where(hole, np.float32(99), depth), k)
    hi = cv2.dilate(depth, k)
    off = filled & ((out < lo - 0.005) | (out > hi + 0.005))
    # Telea on float32 depth put ~99 % of them outside (-1.2 to 2.6 m in a tote 0.3-0.76 m away)
    assert off.sum() <= 0.001 * filled.sum(), (int(off.sum()), int(filled.sum()))
    assert np.array_equal(out[~hole], depth[~hole])
