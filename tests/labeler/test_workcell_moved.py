"""A workcell that slid between the background pass and the round (1-3 cm, 1-3 deg): the
background frame is re-projected along the ICP motion, and the surfaces that the motion
uncovered (the floor strip behind a bin's lip, seen from the low views), which this view's
background frame never saw, are compared with the coloured background model that the other
views fused. Objects without depth standing there are found whole."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.accuracy import iou_f
from collector.runner import collect_sim_session
from datasets.session import Session
from labeler.background import load_background_model
from labeler.config import LabelerConfig
from labeler.label import label_frame
from robot_io.sim.conditions import SENSOR_CONDITIONS


@pytest.mark.slow
def test_no_depth_objects_in_a_displaced_workcell(tmp_path):
    seed = list(SENSOR_CONDITIONS).index("workcell displaced")  # as bench accuracy draws it
    path = collect_sim_session(
        tmp_path / "s", workcell="shelf_bin", rounds=1, grid="five", seed=seed,
        objects=["black_foam_block", "water_bottle", "index_cards"],
        camera_options=dict(SENSOR_CONDITIONS["workcell displaced"]["camera"]),
    )  # fmt: skip
    session = Session.open(path)
    config = LabelerConfig()
    model = load_background_model(session, config)
    assert model.colors is not None and len(model.colors) == len(model.points)
    ious, filled = [], 0
    for c in session.object_captures():
        gt = session.read_gt_mask(c) > 0
        if gt.sum() < 100:
            continue
        bg = session.read_frame(session.background(c.view))
        label = label_frame(session.read_frame(c), bg, model, config)
        assert label.stats["pipeline2d"]["compensated_motion"], (c.key, label.reason)
        filled += label.stats["pipeline2d"]["filled_from_model_px"]
        mask = np.zeros_like(gt) if label.mask is None else label.mask > 0
        ious.append(iou_f(mask, gt)[0])
    assert len(ious) >= 12 and filled > 0
    # without the model's colours in the uncovered strip: mean 0.81, two views 0.0
    assert np.mean(ious) >= 0.93 and min(ious) >= 0.7, np.round(ious, 3)


def test_the_re_projection_knows_a_near_edge_that_moved_over_a_far_surface():
    """A lip (0.5 m) below a wall (1.0 m) moves up by 2 cm: 4 px for the lip, 2 px for the
    wall. The backward map's fixed point shows the wall in the 2 px band the lip now covers
    (the 2D pipeline would call that band a change); those pixels, where the frame sees the
    lip, are marked hidden, and no pixel of either flat surface is."""
    from types import SimpleNamespace

    from labeler.compensate import compensate_background
    from robot_io.poses import make_pose
    from robot_io.types import Intrinsics, RGBDFrame

    K = Intrinsics(64, 48, 100.0, 100.0, 31.5, 23.5)
    depth = np.full((48, 64), 1.0, np.float32)
    depth[24:] = 0.5  # the lip, nearer, in the lower half
    color = np.zeros((48, 64, 3), np.uint8)
    color[24:] = 200
    background = RGBDFrame(color, depth, K, np.eye(4))
    moved = np.full((48, 64), 1.0, np.float32)
    moved[20:] = 0.5  # what the frame sees: the lip 4 px higher
    frame = RGBDFrame(color, moved, K, np.eye(4))
    workcell = SimpleNamespace(T_world_workcell=np.eye(4), T_workcell_world=np.eye(4))
    T_corr = make_pose(t=[0.0, 0.02, 0.0])  # the workcell moved by its inverse: 2 cm up
    c, d, unseen, hidden, _ = compensate_background(background, frame, workcell, T_corr)
    band = np.s_[20:22, 8:56]  # the lip now starts at row 20; the map shows the wall at 20-21
    assert (d[band] > 0.9).all(), "the backward map was expected to show the far wall here"
    assert hidden[band].all()
    assert not hidden[:20].any() and not hidden[22:].any()
    # a frame that sees the far wall there (a thin object lying on it) keeps the pixels
    _, _, _, kept, _ = compensate_background(background, background, workcell, T_corr)
    assert not kept.any()


def test_a_strip_uncovered_behind_a_lip_takes_the_floor_behind_it():
    """Own rig (a model of the view's background frame alone): the floor strip a motion
    uncovered behind a lip takes the colour and depth of the floor next to it, not of the
    lip, nor a mix of the two; a surface the motion only stretched keeps the fill it has
    (its far side is itself), and a region at the image border is left alone."""
    from labeler.compensate import fill_behind_edges

    H, W = 240, 320  # BEHIND_EDGE_PX: 8 px at this width
    depth = np.full((H, W), 0.7, np.float32)  # the floor
    color = np.zeros((H, W, 3), np.uint8)
    color[..., 1] = (np.arange(W) % 200).astype(np.uint8)[None, :]  # its texture along x
    depth[80:] = 0.5  # the lip, nearer
    color[80:] = (200, 0, 0)
    uncovered = np.zeros((H, W), bool)
    uncovered[74:80, 20:140] = True  # the strip behind the lip, 6 px
    depth[74:80, 20:140] = 0.6  # ... where a fill mixed the two sides
    color[74:80, 20:140] = (100, 50, 0)
    uncovered[30:33, 40:60] = True  # holes in the stretched floor, filled with the floor
    uncovered[:5, 100:120] = True  # at the border
    c, d, filled = fill_behind_edges(color, depth, uncovered, W)
    assert filled[74:80, 20:140].all()
    assert not filled[30:33].any() and not filled[:5].any()
    assert np.allclose(d[74:80, 20:140], 0.7)
    # each pixel of the strip takes the floor pixel nearest to it (away from its ends: the
    # one above it), so the texture continues
    assert (c[74:80, 20:140, 0] == 0).all()
    assert (c[74:80, 30:130, 1] == color[73, 30:130, 1]).all()
    assert np.array_equal(c[~filled], color[~filled]) and np.array_equal(d[~filled], depth[~filled])
