"""Distance field against a KD-tree, ICP degeneracy detection, point transforms."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from labeler.config import Pipeline3DConfig
from labeler.distance_field import DistanceField
from labeler.pipeline3d import (
    NormalMatrix,
    frame_points,
    inside_box,
    settled_on_model,
)
from robot_io.poses import make_pose
from robot_io.types import Intrinsics


def _plane(rng, n, axis, value, extent=0.2):
    p = rng.uniform(-extent, extent, (n, 3))
    p[:, axis] = value
    return p


def test_distance_field_matches_kdtree():
    rng = np.random.default_rng(0)
    pts = np.concatenate([_plane(rng, 4000, 2, 0.0), _plane(rng, 4000, 0, 0.1)])
    field = DistanceField.build(pts, [-0.25] * 3, [0.25] * 3, voxel=0.002, clamp=0.03)
    q = rng.uniform(-0.3, 0.3, (20000, 3))
    got = field.lookup(q)
    ref = np.minimum(cKDTree(pts).query(q)[0], 0.03)
    inside = np.all(np.abs(q) < 0.25, axis=1)
    err = np.abs(got - ref)[inside]
    assert np.median(err) < 0.0008 and err.max() < 0.0035  # voxel-centre nearest lookup
    assert np.allclose(got[~inside], 0.03)  # outside the grid: clamp
    # voxel coordinates path gives the same answer
    qv = (field.T_voxel_model[:3, :3] @ q.T).T + field.T_voxel_model[:3, 3]
    assert np.allclose(field.lookup_voxels(qv.astype(np.float32).reshape(-1, 1, 3)), got)
    # round trip through the cache format
    again = DistanceField.from_arrays(field.to_arrays())
    assert np.array_equal(again.lookup(q), got)


def test_distance_field_steps_equal_scipys_exact_transform():
    """The clamped transform (OpenCV's 2D slices and a pass over the slices within the
    clamp) gives every step scipy.ndimage's exact 3D transform gives, on clouds, thin and
    one-voxel boxes, voxels that are not a divisor of the clamp, slices left empty, and
    clamps whose squared distances do not fit in uint8."""
    from scipy import ndimage

    rng = np.random.default_rng(4)
    for trial in range(24):
        voxel = (0.002, 0.0021, 0.0037, 0.005)[trial % 4]
        clamp = (0.03, 0.012, 0.05)[trial % 3]  # 0.05 / 0.002: squared steps past uint8
        hi = rng.uniform(0.002, 0.2, 3)
        hi[trial % 3] = (0.001, 0.3, 0.006)[trial % 3]  # a one-voxel, a long, a thin box
        pts = rng.uniform(0.0, hi, (int(rng.integers(1, 300)), 3))
        pts[: len(pts) // 2, 0] = 0.0  # a wall on the first slice: the others empty of points
        field = DistanceField.build(pts, np.zeros(3), hi, voxel, clamp)
        occupied = np.zeros(field.shape, bool)
        occupied[tuple(np.floor(pts / voxel).astype(int).T)] = True
        dist = ndimage.distance_transform_edt(~occupied, sampling=voxel)
        scaled = np.minimum(dist, clamp) * (255.0 / clamp)
        want = np.round(scaled).astype(np.uint8)
        differ = field.steps != want
        # a distance half-way between two steps: scipy's sum of squared offsets rounds up
        # or down by the nearest voxel it picked among equally near ones (0.006 m of 0.012)
        halfway = np.abs(scaled - np.floor(scaled) - 0.5) < 1e-9
        assert not (differ & ~halfway).any(), (trial, voxel, clamp, field.shape)
        assert np.abs(field.steps.astype(int) - want)[differ].max(initial=0) <= 1


def test_two_parallel_walls_are_degenerate_a_corner_is_not():
    rng = np.random.default_rng(1)
    walls = np.concatenate([_plane(rng, 2000, 1, -0.15), _plane(rng, 2000, 1, 0.15)])
    n_walls = np.zeros_like(walls)
    n_walls[:, 1] = 1.0
    assert NormalMatrix.of(walls, n_walls).eigs[0] < 0.01
    corner = np.concatenate(
        [_plane(rng, 2000, 0, -0.1), _plane(rng, 2000, 1, 0.15), _plane(rng, 2000, 2, 0.0)]
    )
    n_corner = np.zeros_like(corner)
    n_corner[:2000, 0] = n_corner[2000:4000, 1] = n_corner[4000:, 2] = 1.0
    assert NormalMatrix.of(corner, n_corner).eigs[0] > 0.05


def test_a_correction_along_two_parallel_walls_keeps_only_what_they_pin_down():
    rng = np.random.default_rng(2)
    walls = np.concatenate([_plane(rng, 2000, 1, -0.15), _plane(rng, 2000, 1, 0.15)])
    normals = np.zeros_like(walls)
    normals[:, 1] = 1.0
    H = NormalMatrix.of(walls, normals)
    R = cv2.Rodrigues(np.radians([0.5, 1.0, 2.0]))[0]
    T = make_pose(R, [0.004, 0.003, -0.002])
    assert np.allclose(H.pose(H.twist(T)), T, atol=1e-9)
    Tc, kept = H.constrained(T, 0.04)
    # the walls (normal y) fix the motion across them and the tilts about x and z; the
    # slides along x and z and the turn about y are the arm's
    assert kept == 3
    x, xc = H.twist(T), H.twist(Tc)  # (L * rotation about x, y, z, translation x, y, z)
    assert np.abs(xc[[1, 3, 5]]).max() < 1e-9
    assert np.allclose(xc[[0, 2, 4]], x[[0, 2, 4]], atol=1e-9)
    # a corner pins every direction down: the correction is ICP's own
    corner = np.concatenate(
        [_plane(rng, 2000, 0, -0.1), _plane(rng, 2000, 1, 0.15), _plane(rng, 2000, 2, 0.0)]
    )
    n_corner = np.zeros_like(corner)
    n_corner[:2000, 0] = n_corner[2000:4000, 1] = n_corner[4000:, 2] = 1.0
    Tk, kept = NormalMatrix.of(corner, n_corner).constrained(T, 0.04)
    assert kept == 6 and np.allclose(Tk, T, atol=1e-9)


def test_frame_points_and_box():
    K = Intrinsics(8, 6, 10.0, 10.0, 3.5, 2.5)
    depth = np.zeros((6, 8), np.float32)
    depth[2, 5] = 2.0
    T = make_pose(t=[1.0, 0.0, 0.0])
    pts, idx, z = frame_points(depth, K, T)
    assert idx.tolist() == [2 * 8 + 5] and z.tolist() == [2.0]
    assert np.allclose(pts[0], [1.0 + (5 - 3.5) / 10 * 2, (2 - 2.5) / 10 * 2, 2.0], atol=1e-6)
    box = np.array([[1.0, -1.0, 1.0], [2.0, 1.0, 3.0]])
    assert inside_box(pts, box).tolist() == [True]
    assert inside_box(pts, box + [[0, 0, 2.5], [0, 0, 0]]).tolist() == [False]


def test_the_recess_under_the_image_center_is_the_workcell():
    from labeler.roi import recess_roi

    face = np.full((480, 640), 0.5, np.float32)  # a shelf face ...
    assert recess_roi(face) is None  # ... alone: nothing narrows the workcell down
    shelf = face.copy()
    shelf[120:360, 160:480] = 0.9  # ... with a bin opening 40 cm deep
    shelf[400:440, 20:200] = 0.0  # no return on part of the face
    roi = recess_roi(shelf)
    assert roi is not None and roi[120:360, 160:480].all()
    assert not roi[:90].any() and not roi[390:].any() and not roi[:, :130].any()
    assert roi.sum() < 1.3 * 240 * 320  # the opening grown by 16 px, not the face


def test_a_tilted_table_is_no_recess_and_a_tote_filling_the_view_is_one():
    """The far side of a tilted plane is deeper than its near side, but nothing nearer lies
    beyond it (a window of 0.6 of the image width took 37 % of such a view for a recess);
    a tote that fills the view and runs out of it at the bottom has its walls on both sides
    of every floor pixel (that window could not bridge it: its near floor fell out)."""
    from labeler.roi import recess_roi

    rows = np.linspace(0.5, 0.9, 480, dtype=np.float32)[:, None]
    assert recess_roi(np.repeat(rows, 640, axis=1)) is None
    tote = np.full((480, 640), 0.9, np.float32)  # the floor, 30 cm below the rim ...
    tote[:, :40] = tote[:, 600:] = tote[:30] = 0.6  # ... walls left, right and far
    roi = recess_roi(tote)
    assert roi is not None and roi[30:, 40:600].all()  # to the bottom edge, which cuts it
    assert not roi[:, :20].any() and not roi[:, 620:].any()


def test_an_aligned_frame_is_on_the_model_within_the_trigger_or_just_above_it_when_icp_did_most():
    cfg = Pipeline3DConfig()  # icp_settled_factor 1.25
    trigger = 0.002
    assert settled_on_model(0.0077, 0.0020, trigger, cfg)  # on the limit
    assert settled_on_model(0.0077, 0.00245, trigger, cfg)  # just above, the residual quartered
    assert not settled_on_model(0.0045, 0.00245, trigger, cfg)  # ... but ICP did not halve it
    assert not settled_on_model(0.0200, 0.0026, trigger, cfg)  # beyond 1.25x: slid or fit


def test_fused_voxel_means_add_up_as_numpys_unbuffered_add():
    """fuse_points sums each voxel's points with np.bincount, which must add in the points'
    order as np.add.at does: the same float64 sums, bit for bit."""
    from labeler.background import _voxel_sums, fuse_points

    rng = np.random.default_rng(5)
    pts = rng.normal(0.0, 0.1, (50_000, 3))
    voxel = rng.integers(0, 4_000, len(pts))
    want = np.zeros((4_000, 3))
    np.add.at(want, voxel, pts)
    assert np.array_equal(_voxel_sums(voxel, pts, 4_000), want)
    means, _ = fuse_points([pts[:20_000], pts[20_000:]], voxel=0.01, min_points=3)
    assert len(means) and np.all(np.abs(means) < 1.0)
