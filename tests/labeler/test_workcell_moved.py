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
