"""An arm that returns to each viewpoint within a few mm: the object frame and the
background frame of a view are taken from poses 2-3 mm apart, which the image registration
shows as a shift of a few pixels. The depth noise is measured on the background as that
registration resamples it too: the floor and walls seen at a slant read 1 cm off against the
background as it is, and those regions passed for noise that swallowed the object."""

from __future__ import annotations

from benchmarks.accuracy import iou_f
from collector.runner import collect_sim_session
from datasets.session import Session
from labeler.background import load_background_model
from labeler.config import LabelerConfig
from labeler.label import label_frame


def test_a_box_seen_from_poses_a_few_mm_off_its_background_frames(tmp_path):
    """Measured against the background as it is alone, view 0's 3D mask was 0.22 (the noise
    raised to 8 times the view's over the box) and the fused masks 0.92-0.95."""
    path = collect_sim_session(
        tmp_path / "s", workcell="shelf_bin", rounds=1, grid="five", seed=2,
        objects=["kraft_box"], arm_options={"repeatability_m": 0.003},
    )  # fmt: skip
    session = Session.open(path)
    config = LabelerConfig()
    model = load_background_model(session, config)
    for c in session.object_captures():
        label = label_frame(
            session.read_frame(c),
            session.read_frame(session.background(c.view)),
            model,
            config,
            single_masks=True,
        )
        gt = session.read_gt_mask(c) > 0
        assert label.accepted, (c.key, label.reason)
        assert iou_f(label.mask3d > 0, gt)[0] >= 0.8, c.key
        assert iou_f(label.mask > 0, gt)[0] >= 0.92, c.key
