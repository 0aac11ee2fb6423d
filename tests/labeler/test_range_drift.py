"""A depth sensor's range scale that drifted between the background pass and the round (it
warmed up): every surface reads a share of its range nearer or farther. The share is
measured on the surfaces that did not change (labeler.pipeline2d.range_drift); the 2D depth
cue takes it out, and the frame's depth is rescaled by it before the alignment (ICP would
take it for a motion along the optical axis)."""

from __future__ import annotations

import numpy as np

from benchmarks.accuracy import iou_f
from collector.runner import collect_sim_session
from labeler.pipeline2d import range_drift
from tests.labeler.sim_frames import labeled_frames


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


def test_a_round_whose_depth_drifted_is_rescaled_before_it_is_aligned(tmp_path):
    """Each round's depth 1.4 % farther or nearer than the background pass's (8 mm at
    0.6 m). Rescaled only when ICP failed, the frames whose drift ICP took for a 7 mm motion
    kept a 3D mask of IoU 0.0-0.74 (the frame that ICP could not fit, "the aligned frame is
    still 3 mm off the model", was rejected before that); rescaled first, every frame's
    3D mask is 0.88 or more and ICP has nothing left to fit."""
    path = collect_sim_session(
        tmp_path / "s", workcell="shelf_bin", rounds=1, grid="five", seed=3,
        objects=["cracker_box", "tea_box"], camera_options={"range_drift": (0.014, 0.014)},
    )  # fmt: skip
    for c, label, gt in labeled_frames(path, single_masks=True):
        assert label.accepted, (c.key, label.reason)
        drift = label.stats.get("range_drift_3d")
        assert drift is not None and abs(abs(drift) - 0.014) < 0.002, (c.key, drift)
        assert label.stats["background_moved_m"] == 0.0, c.key
        assert iou_f(label.mask3d > 0, gt)[0] >= 0.85, c.key
        assert iou_f(label.mask > 0, gt)[0] >= 0.95, c.key


def test_a_still_sensor_is_not_rescaled(tmp_path):
    """The same session without a drift: no frame's depth is rescaled (what the unchanged
    surfaces measure stays under RANGE_DRIFT_RESCALE)."""
    path = collect_sim_session(
        tmp_path / "s", workcell="shelf_bin", rounds=1, grid="five", seed=3,
        objects=["cracker_box"],
    )  # fmt: skip
    for c, label, _ in labeled_frames(path):
        assert "range_drift_3d" not in label.stats, (c.key, label.stats["range_drift_3d"])
