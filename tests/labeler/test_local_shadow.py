"""A local shadow (a person's or the arm's, robot_io.sim) falls across the workcell between
the background pass and the object's round. Along the workcell's inner edges the sensor has
no depth (in either pass); there the shadow is a brightness change and nothing else, and it
must not be labeled, nor join the object it touches."""

from __future__ import annotations

from collector.runner import collect_sim_session
from datasets.session import Session
from labeler.background import load_background_model
from labeler.config import LabelerConfig
from labeler.label import label_frame


def test_a_shadows_band_along_the_sensor_holes_does_not_join_the_object(tmp_path):
    # seed 308: the shadow covers the bin's ceiling and right wall in views 4 and 14, whose
    # depth holes along the inner edges run down to the box (the band joined it: 5915 and
    # 2310 px off the box, IoU 0.78 and 0.87)
    path = collect_sim_session(
        tmp_path / "s", workcell="shelf_bin", objects=["cracker_box"], rounds=1, grid="five",
        seed=308, camera_options={"local_shadow": 1.0},
    )  # fmt: skip
    s = Session.open(path)
    cfg = LabelerConfig()
    model = load_background_model(s, cfg)
    for c in s.object_captures():
        frame = s.read_frame(c)
        label = label_frame(frame, s.read_frame(s.background(c.view)), model, cfg)
        gt = s.read_gt_mask(c) > 0
        m = label.mask > 0
        off = int((m & ~gt).sum())
        iou = (m & gt).sum() / (m | gt).sum()
        assert off < 0.02 * gt.sum() and iou > 0.97, (c.view, off, round(float(iou), 3))
