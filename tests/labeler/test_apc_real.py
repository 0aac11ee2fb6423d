"""Real data: the APC 2016 sample scene (bin B, 15 RealSense F200 frames) against the
pre-scanned bin model, with the scene's own camera poses.

The 3D pipeline's foreground must reach a mean IoU >= 0.85 against the original system's
segmentation (segm > 0) on the pixels with valid depth. See tests/data/apc2016/label-binB.toml
for what is done about the depth's grid of holes and the model's missing floor and back wall.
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
from labeler.config import load_config
from labeler.pipeline3d import pipeline3d
from labeler.run import label_session

DATA = Path(__file__).resolve().parents[1] / "data" / "apc2016"
SCENE = DATA / "scene-0000"
CONFIG = DATA / "label-binB.toml"


@pytest.fixture(scope="module")
def apc_session(tmp_path_factory) -> Session:
    out = tmp_path_factory.mktemp("apc") / "scene-0000"
    return Session.open(import_apc2016(SCENE, out))


def _segm(session: Session, view: int) -> np.ndarray:
    frame = session.meta["source"]["frames"][str(view)]
    segm = cv2.imread(str(SCENE / "segm" / f"{frame}.segm.png"), cv2.IMREAD_UNCHANGED)
    assert segm is not None, f"missing segm for {frame}"
    return segm > 0


def test_3d_foreground_matches_segm_on_valid_depth(apc_session):
    cfg = load_config(CONFIG)
    assert Path(cfg.model_file).is_file()  # resolved next to the config file
    model = load_background_model(apc_session, cfg)
    assert model.source["kind"] == "file"
    ious = []
    for capture in apc_session.object_captures():
        frame = apc_session.read_frame(capture)
        r3 = pipeline3d(frame, model, cfg.pipeline3d)
        assert r3.failure is None
        valid = frame.depth > 0
        assert 0.2 < valid.mean() < 0.4  # the real grid of holes is there
        pred, gt = r3.mask[valid], _segm(apc_session, capture.view)[valid]
        ious.append((pred & gt).sum() / (pred | gt).sum())
    assert len(ious) == 15
    assert np.mean(ious) >= 0.85, f"mean IoU {np.mean(ious):.3f} per frame {np.round(ious, 3)}"
    assert min(ious) >= 0.75


def test_icp_on_the_two_wall_model_is_refused(apc_session):
    """binB.ply is mostly two parallel side walls: an alignment along them is not
    determined; the check must refuse it, not let ICP slide (this is real data)."""
    cfg = load_config(CONFIG)
    cfg.pipeline3d.icp = "always"
    cfg.pipeline3d.icp_min_fitness = 0.1  # let the degeneracy check, not fitness, decide
    cfg.pipeline3d.icp_max_rmse_m = 0.02
    model = load_background_model(apc_session, cfg)
    for capture in apc_session.object_captures()[:3]:
        r3 = pipeline3d(apc_session.read_frame(capture), model, cfg.pipeline3d)
        assert r3.failure is not None and "degenerate" in r3.failure
        assert r3.stats["icp_min_eig"] < cfg.pipeline3d.icp_degenerate_eig
        assert np.allclose(r3.T_correction, np.eye(4))


def test_label_session_on_real_scene_writes_3d_labels(apc_session, tmp_path):
    cfg = load_config(CONFIG)
    summary = label_session(apc_session.path, run="real", config=cfg)
    assert len(summary.results) == 15 and not summary.bad_inputs
    run = open_run(apc_session, "real")
    frames = list(run.frames())
    assert len(frames) == 15
    ious = []
    for lf in frames:
        mask = lf.mask() > 0
        frame = lf.read_frame()
        valid = frame.depth > 0
        gt = _segm(apc_session, lf.view)
        ious.append((mask[valid] & gt[valid]).sum() / (mask[valid] | gt[valid]).sum())
        placed = [o["name"] for o in apc_session.round_info("round-000")["objects"]]
        assert lf.objects == [
            {"value": 1, "name": "+".join(placed), "names": placed, "pixels": int(mask.sum())}
        ]
    assert np.mean(ious) >= 0.85
    assert summary.accepted >= 12
    assert (summary.run_dir / "overlays" / "round-000.png").is_file()
