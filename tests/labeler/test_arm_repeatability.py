"""An arm that returns to each viewpoint within a few mm: the object frame and the
background frame of a view are taken from poses 2-3 mm apart, which the image registration
shows as a shift of a few pixels. The depth noise is measured on the background as that
registration resamples it too: the floor and walls seen at a slant read 1 cm off against the
background as it is, and those regions passed for noise that swallowed the object."""

from __future__ import annotations

from benchmarks.accuracy import iou_f
from collector.runner import collect_sim_session
from tests.labeler.sim_frames import labeled_frames


def test_a_box_seen_from_poses_a_few_mm_off_its_background_frames(tmp_path):
    """Measured against the background as it is alone, view 0's 3D mask was 0.22 (the noise
    raised to 8 times the view's over the box) and the fused masks 0.92-0.95."""
    path = collect_sim_session(
        tmp_path / "s", workcell="shelf_bin", rounds=1, grid="five", seed=2,
        objects=["kraft_box"], arm_options={"repeatability_m": 0.003},
    )  # fmt: skip
    for c, label, gt in labeled_frames(path, single_masks=True):
        assert label.accepted, (c.key, label.reason)
        assert iou_f(label.mask3d > 0, gt)[0] >= 0.8, c.key
        assert iou_f(label.mask > 0, gt)[0] >= 0.92, c.key
