"""Own-rig data: PNG pairs and intrinsics, nothing else (no camera poses, no workcell pose).

The labeler must build its geometry from the data (a camera-frame background model per
view, the workcell the recess under the image center within the background's own surface)
and label with both pipelines:
- the real ARC 2017 SR300 pair (tests/data/arc2017-suction), imported and labeled with the
  commands a user runs: every hand-drawn item core covered, nothing of the empty tote's
  walls or of the world outside the tote (a neighbouring tote appeared there); and alike
  as another rig or another day would give it: at twice its resolution, cut by 3 rows or
  to narrower columns, turned 90 or 180 degrees, from a noisier sensor or in half the
  light, 20 % brighter, with a box placed outside the tote (or gone from there), with its
  background frame 2 px off;
- a simulated pair exported the same way (intrinsics only) against the simulator's truth,
  one from a stereo sensor (depth noise correlated over blobs, a planar bias), one whose
  shelf moved between the frames, one with changes on the shelf face around the bin.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from benchmarks.accuracy import iou_f
from benchmarks.own_rig import label_as_own_rig
from benchmarks.real_pair import (
    ARC,
    DEPTH_SCALE,
    Framing,
    background_off,
    brighter,
    depth_farther,
    depth_nearer,
    dimmer,
    disparity_steps,
    grey_tote_no_depth_below,
    noisier,
    shadow_below,
    shadow_right,
    thing_gone,
    thing_outside,
    whole_mm,
)
from collector.runner import collect_sim_session
from datasets.labels import open_run
from datasets.session import Session
from labeler.run import label_session
from robolabel import app
from robot_io.sim.conditions import SENSOR_CONDITIONS


def _label_arc_pair(tmp_path: Path, framing: Framing | None = None):
    """The ARC pair in `framing` (benchmarks.real_pair: scaled, cut, turned, edited; the
    whole pair by default) imported and labeled with the commands a user runs: the label
    frame, the label command's output and the share of each hand-drawn region the mask
    covers (items, empty; those cut off left out)."""
    framing = framing or Framing("whole pair")
    rig = framing.write_rig(tmp_path)
    runner = CliRunner()
    out = tmp_path / "session"
    result = runner.invoke(app, [
        "import", "images", str(rig), "--out", str(out),
        "--camera", str(framing.camera_file(tmp_path)), "--depth-scale", str(DEPTH_SCALE),
    ])  # fmt: skip
    assert result.exit_code == 0, result.output
    session = Session.open(out)
    assert session.workcell_pose is None and not session.camera_poses_known
    result = runner.invoke(app, ["label", str(out), "--run", "r"])
    assert result.exit_code == 0, result.output
    lf = next(open_run(session, "r").frames())
    return lf, result.output, framing.covered(lf.mask() > 0)


def _assert_items_and_not_the_tote(covered: dict[str, dict[str, float]]) -> None:
    """Every item core at least half covered, 0.96 of them on average, and no empty region
    over 5 %. The means of these tests are 0.968-0.988 since the colour thresholds are
    measured where the depth did not change (0.957-0.971 before: two of them under 0.96)."""
    items, empty = covered["items"], covered["empty"]
    assert min(items.values()) >= 0.5, items
    assert np.mean(list(items.values())) >= 0.96, items
    assert max(empty.values()) <= 0.05, empty


def test_arc2017_pair_labels_the_items_and_not_the_tote(tmp_path):
    lf, output, covered = _label_arc_pair(tmp_path)
    # the summary line wraps at the console width, where the run path ends: read it whole
    assert "1 accepted" in " ".join(output.split())
    assert lf.accepted, lf.label["reason"]
    pipelines = lf.label["stats"]["pipelines"]
    assert pipelines["2d"]["ran"] and pipelines["3d"]["ran"]
    assert pipelines["3d"]["frame"] == "camera"
    assert lf.label["stats"]["roi"]["from"] == "background surface"
    _assert_items_and_not_the_tote(covered)
    assert (tmp_path / "session" / "labels" / "r" / "overlays" / "round-000.png").is_file()


def test_arc2017_pair_at_twice_its_resolution_labels_as_at_its_own(tmp_path):
    """A camera of another resolution (a 1280 x 720 stereo sensor) sees the same scene: the
    pair upsampled twice must label as the original does. It did not while the coarse pass
    took every 4th pixel at any resolution: at 1280 x 960 it measured the depth noise the
    5x5 median keeps on pixels 2 (not 4) native pixels apart, found it 3.3 times what
    independent noise leaves, and the depth threshold rose over the items (rejected as
    fragmented, the item cores covered 0.12)."""
    lf, _, covered = _label_arc_pair(tmp_path, Framing("2x", scale=2))
    assert lf.label["stats"]["coarse_step"] == 8
    assert lf.accepted, lf.label["reason"]
    _assert_items_and_not_the_tote(covered)


@pytest.mark.parametrize(("cut_rows", "turns"), [(3, 0), (0, 2), (0, 1)])
def test_arc2017_pair_cut_or_turned_labels_as_it_is(tmp_path, cut_rows, turns):
    """The same pair framed 3 rows lower, or from a camera mounted the other way round:
    the coarse pass then samples other pixels of the scene, and the labels must not depend
    on which. They did: the items raised the measured value threshold (0.49, 0.36 against
    the floor's 0.1), counted as calm colour and their shape as depth noise the 5x5 median
    keeps (a factor of 2.4, 3.2), and the depth threshold rose over the items (rejected,
    the item cores covered 0.08 and 0.22). Mounted on its side (turned 90 deg), the
    sensor's holes along image rows were taken for a projector 0.53 m away and erased the
    black mesh cup's lost-return cue (covered 0.44)."""
    rows = (cut_rows, 480) if cut_rows else None
    lf, _, covered = _label_arc_pair(tmp_path, Framing("", rows=rows, turns=turns))
    assert lf.accepted, lf.label["reason"]
    _assert_items_and_not_the_tote(covered)


@pytest.mark.parametrize("cut_rows", [60, 90, 120])
def test_arc2017_pair_framed_16_9_labels_as_it_is(tmp_path, cut_rows):
    """The same pair seen by a 16:9 sensor (360 rows kept): less of the empty tote in view,
    the items a larger share of it. While the depth noise was the spread of frame -
    background over the whole view, it measured the items (b 0.074-0.077 against 0.053 for
    the whole pair): rows 60-420 were rejected as unstable, rows 90-450 lost every item
    (the 3D threshold rose above them). Measured on the far side of the difference, b is
    0.008-0.010 in every framing; the far tote wall, which the sensor read 2-3 cm off
    between the two captures, gets its own (labeler.depth_noise). Rows 120-480 were also
    rejected for their registration: ECC's correlation on what the items leave of the
    background fell under 0.6, while no warp explains the surfaces whose depth did not
    change (a fit of 0.92)."""
    lf, _, covered = _label_arc_pair(tmp_path, Framing("", rows=(cut_rows, cut_rows + 360)))
    assert 0.007 < lf.label["stats"]["depth_noise_b"] < 0.012
    assert lf.accepted, lf.label["reason"]
    _assert_items_and_not_the_tote(covered)


@pytest.mark.parametrize("cols", [(80, 560), (100, 640)], ids=["cols 80-560", "cols 100-640"])
def test_arc2017_pair_cut_to_narrower_columns_labels_as_it_is(tmp_path, cols):
    """A narrower sensor's view of the same tote: the full tote fills most of it and the
    floor outside is cut away, so what did not change is mostly plain wall, whose shading
    the pixel correlations follow. Their fit fell to 0.56-0.73 at the right pose and the
    frame was rejected for its registration (items covered 0.74 by 3D alone in columns
    100-640, two of them missed); the edges of the surfaces whose depth did not change
    peak at the pose (labeler.registration.edge_peak) and confirm it. Accepted, columns
    80-560 labeled 7.5 % of the far tote wall, the middle the SR300 re-read 4 cm nearer,
    while the depth noise map's regions were a tenth of the image's width: narrower than
    in the whole view, they left that middle out of the reach of the noisier sides (its
    regions now span an angle of the view, labeler.depth_noise.REGION_RAD)."""
    lf, _, covered = _label_arc_pair(tmp_path, Framing("", cols=cols))
    assert lf.accepted, lf.label["reason"]
    assert "edges where the depth did not change" in lf.label["stats"]["pipeline2d"]["note"]
    _assert_items_and_not_the_tote(covered)


@pytest.mark.parametrize(
    "framing",
    [Framing("", cols=c) for c in ((80, 560), (100, 640), (0, 540))]
    + [Framing("", rows=(120, 480))],
    ids=["cols 80-560", "cols 100-640", "cols 0-540", "rows 120-480"],
)
def test_arc2017_tote_filling_the_view_is_the_workcell_to_its_edges(framing):
    """The workcell's image from the background frame alone (labeler.roi.surface_roi) when
    the framing cuts the view and the tote runs out of it: every item's place is in it and
    the world outside is not. While the recess was what a window of 0.6 of the image width
    bridged, the tote's near floor (where the image cuts it) fell out of the first two
    framings: the yellow box there lay outside the workcell (covered 0.00 and 0.01). Cut to
    rows 120-480, the tote's far corner runs out of the top of the view with its streaks of
    lost returns (the SR300 loses the walls beside the corner's depth step): the wall there
    broke into holes, steps and islands that no closing joins and no filling encloses, and
    a third of the foil box's place fell out (covered 0.67), until in a recess only another
    surface of its own was not the workcell."""
    from labeler.roi import surface_roi

    depth = cv2.imread(str(ARC / "test-background.depth.png"), cv2.IMREAD_UNCHANGED)
    roi = surface_roi(framing.frame(depth).astype(np.float32) * DEPTH_SCALE)
    assert roi is not None
    covered = framing.covered(roi)
    items, empty = covered["items"], covered["empty"]
    assert min(items.values()) >= 0.95, items
    floor = empty.get("floor outside, left")  # cut off only by columns 100-640
    assert (floor is None and framing.cols == (100, 640)) or floor <= 0.02
    assert empty["neighbouring tote"] <= 0.25  # its box holds some of our tote's rim


@pytest.mark.parametrize("sides", [{"bottom": 30}, {"top": 40, "bottom": 40, "left": 40, "right": 40},
                                   {"left": 80}], ids=["bottom 30", "every side 40", "left 80"])  # fmt: skip
def test_arc2017_returns_lost_out_to_the_image_border_stay_the_workcell(sides):
    """A band of no depth along the image border (a stereo camera's band on the left, a depth
    field narrower than the colour one): the tote runs on into it as far as its nearest
    return, so the yellow box at the bottom edge stays in the workcell, and the floor and
    the neighbouring tote outside stay out. The recess stopped where the returns did: the
    yellow box was 0.39 in the workcell with 30 px lost at the bottom, 0.04 with 40 px lost
    on every side."""
    from labeler.roi import surface_roi

    depth = cv2.imread(str(ARC / "test-background.depth.png"), cv2.IMREAD_UNCHANGED)
    for side, px in sides.items():
        edge = {"top": np.s_[:px], "bottom": np.s_[-px:], "left": np.s_[:, :px],
                "right": np.s_[:, -px:]}[side]  # fmt: skip
        depth[edge] = 0
    roi = surface_roi(depth.astype(np.float32) * DEPTH_SCALE)
    assert roi is not None
    covered = Framing("").covered(roi)
    assert min(covered["items"].values()) >= 0.95, covered["items"]
    assert covered["empty"]["floor outside, left"] <= 0.02
    assert covered["empty"]["neighbouring tote"] <= 0.25


def test_arc2017_grey_tote_item_where_neither_frame_has_depth_is_labeled(tmp_path):
    """The tote grey (its red blended into grey in both frames) and no depth in the lowest
    30 rows of either: the yellow box at the bottom edge is seen by colour alone, in the
    workcell since the recess runs on into the band. It was 0.26 covered while the
    workcell stopped where the returns did. (On the red tote the colour alone does not
    find it: that tote's reflections set the colour threshold above the yellow box's
    change; bench real-pair's "no depth in the lowest 30 rows".)"""
    lf, _, covered = _label_arc_pair(tmp_path, Framing("", edit=grey_tote_no_depth_below))
    assert lf.accepted, lf.label["reason"]
    assert covered["items"]["yellow box"] >= 0.6, covered["items"]
    assert max(covered["empty"].values()) <= 0.05, covered["empty"]


@pytest.mark.parametrize("edit", [depth_nearer, depth_farther])
def test_arc2017_pair_whose_depth_scale_drifted_between_the_passes_labels_as_it_is(tmp_path, edit):
    """The frame's depth 1 % nearer or 2 % farther than the background's (a sensor's range
    scale drifts with its temperature): the drift is measured on the surfaces that did not
    change (labeler.pipeline2d.range_drift) and taken out of the depth cue. The walls,
    6-12 mm off, were labeled: 9.6 % of the right one, 15 % of the far one."""
    lf, _, covered = _label_arc_pair(tmp_path, Framing("", edit=edit))
    assert lf.accepted, lf.label["reason"]
    drift = lf.label["stats"]["pipeline2d"]["range_drift"]
    assert abs(drift - (0.01 if edit is depth_nearer else -0.02)) < 0.003, drift
    _assert_items_and_not_the_tote(covered)


@pytest.mark.parametrize("edit", [noisier, dimmer])
def test_arc2017_pair_from_a_noisier_sensor_or_in_dimmer_light_labels_as_it_is(tmp_path, edit):
    """Another sensor's colour noise (sd 4 grey levels on both frames), or the workcell at
    half the light (the sensor's noise, sd 2, on top): the colour thresholds are measured
    from the pair, so they follow the noise. They did not: the colour cues are 0 where the
    frame lies within the background's range around the pixel, the noise widened that
    range, and the robust spread closed in on the zeros (labeler.pipeline2d.cue_spread):
    the thresholds fell to their floors and 75 % of the right tote wall was labeled (the
    noisier pair was rejected, the mask half the image; the dimmer one was accepted so)."""
    lf, _, covered = _label_arc_pair(tmp_path, Framing("", edit=edit))
    assert lf.accepted, lf.label["reason"]
    _assert_items_and_not_the_tote(covered)


@pytest.mark.parametrize("edit", [shadow_right, shadow_below])
def test_arc2017_pair_with_a_shadow_over_half_the_frame_labels_as_it_is(tmp_path, edit):
    """A person's or the arm's shadow over the right half of the frame (0.4 of the light)
    or its lower half (0.6). Under the right one the colour spread measured 0.029 against
    0.052 in the light (its zeros, labeler.pipeline2d.cue_spread) and 11 % of the far tote
    wall in the light was labeled; under the lower one every pixel correlation with the
    background fell (ECC 0.52, the unchanged surfaces 0.68) and the frame was rejected for
    its registration, though the edges of those surfaces line up at no warp."""
    lf, _, covered = _label_arc_pair(tmp_path, Framing("", edit=edit))
    assert lf.accepted, lf.label["reason"]
    _assert_items_and_not_the_tote(covered)


@pytest.mark.parametrize("edit", [brighter, thing_outside, thing_gone, background_off])
def test_arc2017_pair_changed_as_on_another_day_labels_as_it_is(tmp_path, edit):
    """What changes between two real captures besides the items: the labels stay, and the
    frame is not rejected for its registration. It was, for the first, second and last of
    these, the labels right: on a full tote the colour alone cannot tell which pixels did
    not change (its robust spread takes part of the change for noise), and the
    registration's fit fell to 0.62-0.71; over the surfaces whose depth did not change it
    is 0.80-0.88. A box gone from outside the tote is not 'left in the background pass'."""
    lf, _, covered = _label_arc_pair(tmp_path, Framing("", edit=edit))
    assert lf.accepted, lf.label["reason"]
    _assert_items_and_not_the_tote(covered)  # the box outside lies in "floor outside, left"


@pytest.mark.parametrize("edit", [whole_mm, disparity_steps])
def test_arc2017_pair_in_another_sensors_depth_steps_labels_as_it_is(tmp_path, edit):
    """The pair's depth (0.1 mm units) in whole millimetres, as OpenNI2 gives it, or in the
    1/8 px disparity steps of a Kinect-class structured-light sensor (1 mm at 0.6 m):
    labeled as the pair is, every item found and the tote's walls and the outside left."""
    lf, _, covered = _label_arc_pair(tmp_path, Framing("", edit=edit))
    assert lf.accepted, lf.label["reason"]
    _assert_items_and_not_the_tote(covered)


def test_simulated_pair_without_poses_labels_like_the_truth(sim_session, tmp_path):
    summary, labeled = label_as_own_rig(Session.open(sim_session), tmp_path)
    assert not summary.bad_inputs
    # no camera poses: the round consensus is skipped, and each label says why
    assert "no camera poses" in summary.consensus["skipped"]
    ious = []
    for lf, gt, _ in labeled:
        assert lf.label["stats"]["pipelines"]["3d"]["frame"] == "camera"
        assert lf.label["consensus"]["ran"] is False
        assert "no camera poses" in lf.label["consensus"]["why"]
        if gt.sum() < 100:  # hidden behind the bin's lip from this view
            continue
        mask = lf.mask() > 0
        ious.append(iou_f(mask, gt)[0])
    assert len(ious) >= 8
    assert np.mean(ious) >= 0.93, np.round(ious, 3)
    assert summary.accepted >= 0.7 * len(summary.results)


def test_posed_session_without_a_workcell_pose_labels_in_world_frame(sim_session):
    """An arm's poses but no workcell pose (a rig not yet calibrated for its bin): one
    background model fused in the world frame from every view, the interior bounded by the
    background's own surface, nothing of the simulator's bin pose."""
    meta_path = Path(sim_session) / "session.json"
    meta = json.loads(meta_path.read_text())
    meta["workcell"].pop("T_world_workcell")
    meta["workcell"].pop("size", None)
    meta_path.write_text(json.dumps(meta))
    session = Session.open(sim_session)
    assert session.workcell_pose is None and session.camera_poses_known
    summary = label_session(session.path, run="r", overlays=False)
    assert not summary.bad_inputs
    ious = []
    for lf in open_run(session, "r").frames():
        assert lf.label["stats"]["pipelines"]["3d"]["frame"] == "world"
        assert lf.label["stats"]["roi"]["from"] == "background surface"
        gt = session.read_gt_mask(session.get(lf.pass_name, lf.view)) > 0
        if gt.sum() < 100:
            continue
        mask = lf.mask() > 0
        ious.append(iou_f(mask, gt)[0])
    assert len(ious) >= 8
    assert np.mean(ious) >= 0.93, np.round(ious, 3)
    assert summary.accepted >= 0.7 * len(summary.results)


def test_a_stereo_sensors_pair_without_poses_keeps_its_noise_out_of_the_labels(tmp_path):
    # a stereo sensor's depth noise is correlated over blobs wider than the 2D pipeline's 5x5
    # median, which then does not average it out: assumed independent, the blobs became
    # labels (this session's worst frame at IoU 0.16)
    sim = Session.open(
        collect_sim_session(
            tmp_path / "sim", objects=["dice", "cracker_box"], rounds=1, grid="five", seed=9,
            camera_options=SENSOR_CONDITIONS["stereo noise and bias"]["camera"],
        )
    )  # fmt: skip
    summary, labeled = label_as_own_rig(sim, tmp_path)
    ious = []
    for lf, gt, _ in labeled:
        assert lf.label["stats"]["pipeline2d"]["median_noise_factor"] > 1.5, lf.label["stats"]
        ious.append(iou_f(lf.mask() > 0, gt)[0])
    assert min(ious) >= 0.9 and np.mean(ious) >= 0.95, np.round(ious, 3)
    assert summary.accepted == len(summary.results)


def test_a_pair_whose_workcell_moved_does_not_label_the_border_the_motion_uncovers(tmp_path):
    """The shelf moved 2 cm between the background frame and the object frame (no poses):
    ICP aligns the view's own model and the background frame is re-projected along the
    motion. The border the motion uncovers is seen by neither the frame nor the model built
    from it: no evidence there, for 3D as for 2D (it was labeled: IoU 0.03)."""
    from benchmarks.accuracy import CONDITIONS

    sim = Session.open(collect_sim_session(
        tmp_path / "sim", objects=["dice"], grid="five", seed=0,
        camera_options=CONDITIONS["background moved"]["camera"]))  # fmt: skip
    summary, labeled = label_as_own_rig(sim, tmp_path / "own")
    ious = [iou_f(lf.mask() > 0, gt)[0] for lf, gt, _ in labeled]
    assert len(ious) == 5 and min(ious) >= 0.9, ious
    assert summary.accepted == 5


def test_changes_on_the_shelf_face_around_the_bin_are_not_labels(tmp_path):
    """Without a workcell pose the background's surface bounds the workcell, and a shelf's
    face is as much surface as its bin: cables swinging across it and a box appearing on
    the shelf below became labels (IoU 0.03-0.74). The bin is the recess under the image
    center (labeler.roi.recess_roi), and only it can hold the objects."""
    sim = Session.open(collect_sim_session(
        tmp_path / "sim", objects=["cracker_box", "dice"], grid="five", seed=0,
        camera_options=SENSOR_CONDITIONS["outside changes"]["camera"]))  # fmt: skip
    summary, labeled = label_as_own_rig(sim, tmp_path / "own")
    ious = [iou_f(lf.mask() > 0, gt)[0] for lf, gt, _ in labeled]
    assert len(ious) == 10 and min(ious) >= 0.95, ious
    assert summary.accepted == 10
    roi = labeled[0][0].label["stats"]["roi"]
    assert roi["from"] == "background surface" and roi["pixels"] < 0.6 * 640 * 480, roi
