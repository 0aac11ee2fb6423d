"""Real data: the APC 2016 sample scene (bin B, 15 RealSense F200 frames, four objects, no
empty-bin frames) labeled with the default config and only what the data gives: the
pre-scanned bin model (placed with the scene's bin pose) and the scene's camera poses.

The model lacks the bin's floor and back wall: the labeler derives the interior from the
model, fills the faces the scan lacks where the frames see them, and renders each view's
background from the coloured model so that both pipelines run. Scored against the original
system's segmentation (`segm`, a reference, not hand-made truth): 3D on valid-depth
pixels, fused on all pixels.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from datasets.importers.apc2016 import import_apc2016
from datasets.labels import open_run
from datasets.session import Session
from labeler.background import load_background_model
from labeler.config import LabelerConfig, load_config
from labeler.label import label_frame
from labeler.pipeline3d import pipeline3d
from labeler.run import label_session
from labeler.session_backgrounds import SessionBackgrounds

DATA = Path(__file__).resolve().parents[1] / "data" / "apc2016"
SCENE = DATA / "scene-0000"
MODEL = DATA / "models" / "bins" / "binB.ply"


@pytest.fixture(scope="module")
def apc_session(tmp_path_factory) -> Session:
    out = tmp_path_factory.mktemp("apc") / "scene-0000"
    return Session.open(import_apc2016(SCENE, out))


@pytest.fixture(scope="module")
def scores(apc_session) -> dict:
    """Every frame labeled with the default config and the bin model: per-frame IoU."""
    cfg = LabelerConfig(model_file=str(MODEL))
    bgs = SessionBackgrounds(apc_session, cfg)
    out: dict = {"iou3d": [], "fused": [], "labels": []}
    for c in apc_session.object_captures():
        frame = apc_session.read_frame(c)
        label = label_frame(
            frame, bgs.frame(c.view, c.T_world_camera), bgs.model(c.view), cfg,
            single_masks=True, objects=4,
        )  # fmt: skip
        gt = _segm(apc_session, c.view)
        valid = frame.depth > 0
        m3, mf = label.mask3d[valid], label.mask > 0
        out["iou3d"].append((m3 & gt[valid]).sum() / (m3 | gt[valid]).sum())
        out["fused"].append((mf & gt).sum() / (mf | gt).sum())
        out["labels"].append(label)
    return out


def _segm(session: Session, view: int) -> np.ndarray:
    frame = session.meta["source"]["frames"][str(view)]
    segm = cv2.imread(str(SCENE / "segm" / f"{frame}.segm.png"), cv2.IMREAD_UNCHANGED)
    assert segm is not None, f"missing segm for {frame}"
    return segm > 0


def test_the_model_says_which_faces_it_lacks(apc_session):
    model = load_background_model(apc_session, LabelerConfig(model_file=str(MODEL)))
    faces = model.source["faces"]["faces"]
    assert faces["xmin"] == "open"  # the cameras look in through the front
    assert faces["ymin"] == faces["ymax"] == "scanned"  # the side walls
    assert faces["zmin"] == faces["xmax"] == "missing"  # no floor, no back wall in the scan
    # the back wall is placed where the frames see it, not at the end of the side walls
    back = model.source["faces"]["coverage"]["xmax_from_frames"]
    assert 0.42 < back < 0.435


def test_every_frame_is_labeled_by_both_pipelines(scores):
    assert len(scores["labels"]) == 15
    for label in scores["labels"]:
        assert label.mask is not None and label.mask.any()
        pipelines = label.stats["pipelines"]
        assert pipelines["3d"]["ran"] and pipelines["2d"]["ran"]
        assert "rendered" in pipelines["2d"]["background"]


def test_labels_overlap_the_reference(scores):
    """What the default config reaches today (see the next test for the issue's target)."""
    assert np.mean(scores["iou3d"]) >= 0.72, np.round(scores["iou3d"], 3)
    assert np.mean(scores["fused"]) >= 0.55, np.round(scores["fused"], 3)


@pytest.mark.xfail(
    strict=True,
    reason="issue 10 target not met: 3D 0.77 / fused 0.62 mean IoU vs segm today; the 73 % "
    "of pixels without depth and a background rendered from a sparse scan leave the fused "
    "mask short of the reference",
)
def test_issue_target_on_the_apc_scene(scores):
    assert np.mean(scores["iou3d"]) >= 0.85 and np.mean(scores["fused"]) >= 0.85


def test_label_session_on_real_scene_writes_labels(apc_session, tmp_path):
    cfg = LabelerConfig(model_file=str(MODEL))
    summary = label_session(apc_session.path, run="real", config=cfg)
    assert len(summary.results) == 15 and not summary.bad_inputs
    frames = list(open_run(apc_session, "real").frames())
    assert len(frames) == 15
    placed = [o["name"] for o in apc_session.round_info("round-000")["objects"]]
    for lf in frames:
        assert lf.objects[0]["names"] == placed
    assert (summary.run_dir / "overlays" / "round-000.png").is_file()


def test_icp_on_the_two_wall_model_keeps_the_pose_where_it_cannot_slide(apc_session):
    """binB.ply alone (its interior given, no faces filled in) is mostly two parallel side
    walls: an alignment along them is not determined. ICP must not slide there: the
    correction keeps the arm's pose along the weak directions, and what is left does not
    bring the frame onto the model, so it is refused (this is real data). label-binB.toml
    only gives that interior."""
    cfg = load_config(DATA / "label-binB.toml")
    cfg.pipeline3d.icp = "always"
    cfg.pipeline3d.icp_min_fitness = 0.1  # let the degeneracy check, not fitness, decide
    cfg.pipeline3d.icp_max_rmse_m = 0.02
    model = load_background_model(apc_session, cfg)
    for capture in apc_session.object_captures()[:3]:
        r3 = pipeline3d(apc_session.read_frame(capture), model, cfg.pipeline3d)
        assert r3.stats["icp_degenerate"]
        assert r3.stats["icp_min_eig"] < cfg.pipeline3d.icp_degenerate_eig
        assert r3.stats["icp_constrained_dof"] < 6
        assert r3.failure is not None and np.allclose(r3.T_correction, np.eye(4))
