"""The IR projector's shadows (labeler.projector_shadows): the projector's side and offset
measured on the background pass, and the band of holes an object casts not taken for it.

The synthetic scenes draw each shadow from its geometry alone: a box from column a to b at
depth zn on a floor at zf, with the projector `offset` m along the camera's x axis, leaves
no depth on f * |offset| * (1/zn - 1/zf) columns beside it, on its left for offset > 0."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from collector.runner import collect_sim_session
from datasets.session import Session
from labeler.background import load_background_model
from labeler.config import LabelerConfig
from labeler.label import label_frame
from labeler.projector_shadows import measure_projector_offset, projector_shadow
from robot_io.devices import make_camera
from robot_io.sim.conditions import SENSOR_CONDITIONS

F, CX, H, W, FLOOR = 600.0, 320.0, 120, 640, 0.6


def _box(depth, rows, a, b, zn, offset):
    """Put a box in columns a..b-1 at depth zn; returns its shadow's columns."""
    depth[rows, a:b] = zn
    w = int(round(F * abs(offset) * (1 / zn - 1 / FLOOR)))
    cols = slice(a - w, a) if offset > 0 else slice(b, b + w)
    depth[rows, cols] = 0.0
    return cols


def _background(offset: float, rng) -> np.ndarray:
    depth = np.full((H, W), FLOOR, np.float32)
    for k, zn in enumerate((0.42, 0.47, 0.52, 0.55)):
        _box(depth, slice(10 + 25 * k, 30 + 25 * k), 80 + 140 * k, 150 + 140 * k, zn, offset)
    depth[rng.random((H, W)) < 0.01] = 0.0  # single-pixel dropouts
    return depth


def test_the_offset_and_its_side_are_measured_on_the_background_pass():
    rng = np.random.default_rng(0)
    for offset in (0.04, -0.03, 0.055):
        measured, evidence = measure_projector_offset([_background(offset, rng)], F)
        assert measured is not None and abs(measured / offset - 1) < 0.1, (offset, evidence)
        assert evidence["share"] > 0.95


def test_holes_on_both_sides_of_edges_are_no_projector():
    depth = np.full((H, W), FLOOR, np.float32)
    for k, zn in enumerate((0.42, 0.47, 0.52, 0.55)):
        a, b = 80 + 140 * k, 150 + 140 * k
        depth[10:110, a:b] = zn
        depth[10:110, a - 4 : a] = depth[10:110, b : b + 4] = 0.0  # dropouts along each edge
    measured, evidence = measure_projector_offset([depth], F)
    assert measured is None and evidence["runs"] >= 100 and evidence["share"] < 0.6
    assert measure_projector_offset([np.full((H, W), FLOOR, np.float32)], F)[0] is None


def test_one_sided_holes_that_ask_for_a_projector_beyond_the_sensor_are_none():
    """The real ARC tote background turned by 90 deg (the SR300's baseline then vertical):
    44 hole runs along its rows, 86 % on one side, would need a projector 0.23-0.62 m from
    the camera. Taken for one, its bands erased a black mesh cup's lost-return cue."""
    import cv2

    arc = Path(__file__).resolve().parents[1] / "data" / "arc2017-suction"
    depth = cv2.imread(str(arc / "test-background.depth.png"), cv2.IMREAD_UNCHANGED)
    K = np.loadtxt(arc / "test-camera-intrinsics.txt")
    turned = np.ascontiguousarray(np.rot90(depth, -1)).astype(np.float32) * 1e-4
    measured, evidence = measure_projector_offset([turned], K[1, 1])
    assert measured is None and evidence["share"] >= 0.8 and evidence["runs"] >= 40
    assert abs(evidence["implausible_offset_m"]) > 0.15


def test_the_band_an_object_casts_is_shadow_and_a_no_return_object_is_not():
    offset = 0.04
    bg = np.full((H, W), FLOOR, np.float32)
    frame = bg.copy()
    band = np.zeros((H, W), bool)
    band[20:100, _box(frame, slice(20, 100), 200, 300, 0.45, offset)] = True
    frame[30:90, 450:520] = 0.0  # an object without an IR return, nothing nearer beside it
    shadow = projector_shadow(frame, bg, F, CX, offset)
    assert band.sum() == 13 * 80 and shadow[band].all()  # 600 * 0.04 * (1/0.45 - 1/0.6) px
    assert not shadow[30:90, 450:520].any()
    assert not shadow[:, 300:].any()  # the box's other side is lit
    # the projector on the other side lights that band: it is no shadow of this box then
    assert not projector_shadow(frame, bg, F, CX, -offset)[band].any()
    # a crop sees the same: its cx is shifted by the crop's origin
    crop = projector_shadow(frame[:, 150:350], bg[:, 150:350], F, CX - 150, offset)
    assert (crop == shadow[:, 150:350]).all()


def test_a_soda_can_under_projector_shadows_is_labeled_without_its_shadow(tmp_path):
    cam = SENSOR_CONDITIONS["projector shadows"]["camera"]
    session = Session.open(collect_sim_session(
        tmp_path / "s", objects=["soda_can"], grid="five", seed=1, camera_options=cam))  # fmt: skip
    cfg = LabelerConfig()
    model = load_background_model(session, cfg, use_cache=False)
    measured = model.source["projector"]["offset_m"]
    assert abs(measured / cam["projector_offset_m"] - 1) < 0.1, model.source["projector"]
    blind = load_background_model(session, cfg, use_cache=False)
    blind.source["projector"] = {"offset_m": None}  # as if nothing had been measured
    fp = {"measured": 0, "blind": 0}
    for c in session.object_captures():
        frame, bg = session.read_frame(c), session.read_frame(session.background(c.view))
        gt = session.read_gt_mask(c) > 0
        new_holes = (frame.depth == 0) & (bg.depth > 0)
        for name, m in (("measured", model), ("blind", blind)):
            mask = label_frame(frame, bg, m, cfg).mask > 0
            fp[name] += int((mask & ~gt & new_holes).sum())
            if name == "measured":
                assert (mask & gt).sum() / (mask | gt).sum() >= 0.97, c.view
                assert (mask & ~gt).sum() < 0.01 * gt.sum(), c.view
    assert fp["blind"] > 10 * max(fp["measured"], 10), fp


def test_a_real_d435_frame_shows_its_second_imager_on_the_right():
    """A D435 (tests/data/realsense) has no depth where its right imager, 50 mm along +x,
    does not see the surface: the band on the left of near things. Read as the labeler
    reads it (the RealSense backend aligns the depth to the colour camera)."""
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 (the RealSense SDK) is not installed")
    bag = Path(__file__).parents[1] / "data" / "realsense" / "single_depth_color_640x480.bag"
    with make_camera("realsense", {"file": str(bag)}) as cam:
        frame = cam.read()
    measured, evidence = measure_projector_offset([frame.depth], frame.intrinsics.fx)
    assert evidence["runs"] >= 100 and evidence["share"] > 0.9, evidence
    # the bands are wider than the bare geometry of a 50 mm baseline (the stereo matcher
    # drops pixels near edges too), in proportion: an effective 60-90 mm
    assert measured is not None and 0.04 < measured < 0.1, (measured, evidence)


def test_an_own_rig_session_measures_one_projector_over_all_its_views(tmp_path):
    """Without poses each view has a model of its own background frame, but the sensor is
    the session's: a view alone shows too few depth edges (a top view: none) or only the
    holes along a wall seen edge-on, all on one side (-0.0145 m measured there)."""
    from benchmarks.own_rig import label_as_own_rig

    cam = SENSOR_CONDITIONS["projector shadows"]["camera"]
    sim = Session.open(collect_sim_session(
        tmp_path / "s", objects=["soda_can"], grid="five", seed=0, camera_options=cam))  # fmt: skip
    summary, labeled = label_as_own_rig(sim, tmp_path / "own")
    assert summary.accepted == 5
    for lf, gt, _ in labeled:
        measured = lf.label["stats"]["pipeline2d"]["projector"]["offset_m"]
        assert abs(measured / cam["projector_offset_m"] - 1) < 0.1, (lf.view, measured)
        mask = lf.mask() > 0
        assert (mask & gt).sum() / (mask | gt).sum() >= 0.97, lf.view
