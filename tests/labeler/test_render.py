"""Rendering a background from a point cloud (labeler.prescanned.render_background): the
z-buffer, and the quick gap fill the motion compensation uses."""

from __future__ import annotations

import numpy as np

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


def test_the_quick_fill_puts_a_sparse_splat_of_a_slanted_floor_at_the_floors_depth():
    # ~60,000 points scattered over the view of a floor that recedes from 0.5 to 0.8 m: the
    # render's grid at half resolution has about one point per cell, so ~45 % of its cells
    # are gaps between splatted points, as in a background model's view
    K = Intrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 639, 60000), rng.uniform(0, 479, 60000)
    z = 0.5 + 0.3 * v / 479
    pts = np.column_stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z])
    colors = np.full((len(pts), 3), 120, np.uint8)
    r = render_background(pts, colors, np.eye(4), K, quick_fill=True)
    seen = ~r.unseen
    assert seen.mean() > 0.95
    rows = np.broadcast_to(np.arange(480)[:, None], (480, 640))
    floor = 0.5 + 0.3 * rows / 479
    err = np.abs(r.depth - floor)[seen]
    # within 5 mm of the floor everywhere it is seen: the gaps hold the mean of the points
    # around them (Telea's inpainting of float depth gave -2.3 to 3.3 m there)
    assert np.percentile(err, 99.9) < 0.005, np.percentile(err, [50, 99, 99.9])
    assert np.all(r.color[seen] == 120)
