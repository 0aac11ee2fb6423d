"""A depth sensor's range scale that drifted between the background pass and the round (it
warmed up): every surface reads a share of its range nearer or farther. The share is
measured on the surfaces that did not change (labeler.pipeline2d.range_drift); the 2D depth
cue takes it out, and when ICP cannot fit what no rigid motion explains, the frame's depth
is rescaled by it and aligned again."""

from __future__ import annotations

import numpy as np

from benchmarks.accuracy import iou_f
from collector.runner import collect_sim_session
from datasets.session import Session
from labeler.background import load_background_model
from labeler.config import LabelerConfig
from labeler.label import label_frame
from labeler.pipeline2d import range_drift


def test_range_drift_is_the_share_of_the_range_the_unchanged_surfaces_moved():
    """A floor and a wall (0.5-0.8 m) read 1.2 % nearer, an object 5 cm nearer over a fifth
    of the view: the drift is the floor's and the wall's, not the object's; too few
    unchanged pixels (the object over 95 % of the view) measure none."""
    rng = np.random.default_rng(0)
    bgd = np.linspace(0.5, 0.8, 100 * 80, dtype=np.float32).reshape(80, 100)
    bgd += rng.normal(0, 0.001, bgd.shape).astype(np.float32)
    depth = bgd * np.float32(1 - 0.012)
    depth[:16] = bgd[:16] - 0.05  # the object
    both = np.ones(bgd.shape, bool)
    assert abs(range_drift(bgd - depth, bgd, both) - 0.012) < 0.0005
    depth[:76] = bgd[:76] - 0.05
    assert range_drift(bgd - depth, bgd, both) == 0.0


def test_a_round_whose_depth_drifted_is_aligned_and_labeled(tmp_path):
    """Each round's depth 1.4 % farther or nearer than the background pass's (8 mm at
    0.6 m): ICP found no rigid motion that fits ("the aligned frame is still 3 mm off the
    model") and the frames were rejected, their masks the 3D pipeline's alone."""
    path = collect_sim_session(
        tmp_path / "s", workcell="shelf_bin", rounds=1, grid="five", seed=3,
        objects=["cracker_box", "tea_box"], camera_options={"range_drift": (0.014, 0.014)},
    )  # fmt: skip
    session = Session.open(path)
    config = LabelerConfig()
    model = load_background_model(session, config)
    realigned = []
    for c in session.object_captures():
        label = label_frame(
            session.read_frame(c), session.read_frame(session.background(c.view)), model, config
        )
        assert label.accepted, (c.key, label.reason)
        drift = label.stats.get("range_drift_3d")
        if drift is not None:  # else the rigid fit took it (mostly along the optical axis)
            assert abs(abs(drift) - 0.014) < 0.002, drift
            realigned.append(c.key)
        assert iou_f(label.mask > 0, session.read_gt_mask(c) > 0)[0] >= 0.95, c.key
    # 4 of round-001's 5 frames (the drift's sign that ICP cannot take up as a motion)
    assert len(realigned) >= 3, realigned
