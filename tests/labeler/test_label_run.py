"""Labels runs: the format contract, provenance, idempotence, never overwriting a run."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from datasets.png import read_png
from datasets.session import Session
from labeler.background import load_background_model
from labeler.config import LabelerConfig, config_hash, load_config
from labeler.errors import LabelError
from labeler.run import check_run_name, label_capture, label_session, start_run
from labeler.session_backgrounds import SessionBackgrounds


def test_run_format_and_provenance(sim_session):
    summary = label_session(sim_session, run="r1")
    run = sim_session / "labels" / "r1"
    info = json.loads((run / "run.json").read_text())
    cfg = LabelerConfig()
    assert info["run"] == "r1" and info["config_hash"] == config_hash(cfg)
    assert info["config"] == cfg.to_dict() and info["background_model"]["kind"] == "fused"
    canon = json.dumps(cfg.to_dict(), sort_keys=True, separators=(",", ":"), default=str)
    assert info["config_hash"] == hashlib.sha256(canon.encode()).hexdigest()
    s = Session.open(sim_session)
    c = s.get("round-000", 7)
    d = run / "round-000" / "view-07"
    lj = json.loads((d / "label.json").read_text())
    assert lj["pass"] == "round-000" and lj["view"] == 7 and lj["accepted"] is True
    assert 0.5 <= lj["quality"] <= 1.0 and lj["reason"] is None
    assert lj["objects"] == [
        {"value": 1, "name": "crayola_box", "pixels": lj["objects"][0]["pixels"]}
    ]
    inputs = lj["provenance"]["inputs"]
    bg = s.background(7)
    assert inputs["color"] == c.sha256["color"] and inputs["depth"] == c.sha256["depth"]
    assert inputs["background_color"] == bg.sha256["color"]
    assert inputs["background_depth"] == bg.sha256["depth"]
    assert (
        inputs["background_model"]
        == json.loads((run / "run.json").read_text())["background_model"]["sha256"]
    )
    assert lj["provenance"]["config_hash"] == info["config_hash"]
    assert {"pipeline2d", "pipeline3d", "agreement_iou"} <= set(lj["stats"])
    assert "icp_ran" in lj["stats"]["pipeline3d"] and "ecc_cc" in lj["stats"]["pipeline2d"]
    assert lj["timing_ms"]["total"] > 0
    mask = read_png(d / "mask.png", "mask")
    conf = read_png(d / "confidence.png", "mask")
    assert mask.shape == conf.shape == (480, 640) and set(np.unique(mask)) <= {0, 1}
    assert lj["objects"][0]["pixels"] == int((mask == 1).sum()) > 1000
    gt = s.read_gt_mask(c) > 0
    assert ((mask > 0) & gt).sum() / ((mask > 0) | gt).sum() > 0.9
    assert conf[mask > 0].mean() > 100
    assert summary.overlays is not None and (summary.overlays / "round-000.png").is_file()


def test_a_run_is_never_overwritten(sim_session):
    label_session(sim_session, run="r1")
    before = {p: p.read_bytes() for p in (sim_session / "labels" / "r1").rglob("*") if p.is_file()}
    with pytest.raises(LabelError, match="never overwritten"):
        label_session(sim_session, run="r1")
    after = {p: p.read_bytes() for p in (sim_session / "labels" / "r1").rglob("*") if p.is_file()}
    assert before == after
    from robolabel import app

    result = CliRunner().invoke(app, ["label", str(sim_session), "--run", "r1"])
    assert result.exit_code == 1 and "never overwritten" in " ".join(result.output.split())
    # a second run goes beside the first; captures are untouched
    label_session(sim_session, run="r2")
    assert sorted(p.name for p in (sim_session / "labels").iterdir()) == ["r1", "r2"]
    # label and relabel share one rule for run names: a folder name, nothing outside labels/
    for bad in ("../x", ".hidden", "a b"):
        with pytest.raises(LabelError, match="run name"):
            label_session(sim_session, run=bad)
    with pytest.raises(LabelError, match="run name"):
        check_run_name("")
    assert sorted(p.name for p in (sim_session / "labels").iterdir()) == ["r1", "r2"]


def test_label_capture_is_idempotent(sim_session):
    s = Session.open(sim_session)
    cfg = LabelerConfig()
    bgs = SessionBackgrounds(s, cfg)
    run_dir = start_run(s, "r", cfg, bgs)
    c = s.get("round-001", 0)
    first = label_capture(s, c, bgs, cfg, run_dir)
    assert not first.skipped
    stamp = (run_dir / "round-001" / "view-00" / "label.json").stat().st_mtime_ns
    again = label_capture(s, c, bgs, cfg, run_dir)
    assert again.skipped and again.accepted == first.accepted
    assert (run_dir / "round-001" / "view-00" / "label.json").stat().st_mtime_ns == stamp
    # another config is refused for this run
    other = LabelerConfig()
    other.pipeline3d.fg_distance_m = 0.008
    with pytest.raises(LabelError, match="config"):
        start_run(s, "r", other, SessionBackgrounds(s, other))


def test_background_model_is_cached_in_the_session(sim_session):
    s = Session.open(sim_session)
    cfg = LabelerConfig()
    m1 = load_background_model(s, cfg)
    cached = list((sim_session / "cache").glob("background-*.npz"))
    assert len(cached) == 1
    m2 = load_background_model(s, cfg)
    assert m2.sha256 == m1.sha256 and np.array_equal(m2.field.steps, m1.field.steps)
    # the points are stored as float32, and the model built is already those points: a
    # model fresh from its build labels exactly as the same model loaded from the cache
    assert m1.points.dtype == m2.points.dtype == np.float64
    assert np.array_equal(m2.points, m1.points)
    for name in ("T_world_workcell", "interior", "keep_box"):
        assert np.array_equal(getattr(m2, name), getattr(m1, name)), name
    assert m2.source == {**m1.source} and m2.field.voxel == m1.field.voxel
    assert np.load(cached[0])["field_steps"].shape == m1.field.shape  # plain .npz for numpy


def test_config_file(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[label]\nmodel_file = "bin.ply"\n[label.pipeline3d]\nfg_distance_m = 0.008\n')
    cfg = load_config(p)
    assert cfg.pipeline3d.fg_distance_m == 0.008 and cfg.model_file == str(tmp_path / "bin.ply")
    assert config_hash(cfg) != config_hash(LabelerConfig())
    p.write_text("[label.pipeline3d]\nno_such_key = 1\n")
    with pytest.raises(LabelError, match="no_such_key"):
        load_config(p)
    p.write_text("[collect]\nseed = 1\n")
    with pytest.raises(LabelError, match=r"\[label\]"):
        load_config(p)


def test_config_hash_follows_every_change_of_a_config():
    """config_hash keeps the hashes it made (by the config's repr): a config changed in
    place, down to a nested list, hashes anew, and as the JSON says."""
    cfg = LabelerConfig()
    first = config_hash(cfg)
    cfg.pipeline3d.icp_max_corr_m[-1] = 0.009
    canon = json.dumps(cfg.to_dict(), sort_keys=True, separators=(",", ":"), default=str)
    assert config_hash(cfg) == hashlib.sha256(canon.encode()).hexdigest() != first
    cfg.pipeline3d.icp_max_corr_m[-1] = LabelerConfig().pipeline3d.icp_max_corr_m[-1]
    assert config_hash(cfg) == first == config_hash(LabelerConfig())


def test_a_background_depth_read_alone_is_the_frames_depth(sim_session):
    """SessionBackgrounds.depth (the round consensus's, which decodes no colour when the
    frame is not kept) gives the decoded frame's depth, kept or not."""
    from labeler.session_backgrounds import SessionBackgrounds

    s = Session.open(sim_session)
    few = SessionBackgrounds(s, LabelerConfig(), keep_frames=1)
    every = SessionBackgrounds(s, LabelerConfig())
    for view in s.view_ids:
        want = every.frame(view).depth
        assert np.array_equal(few.depth(view), want)  # read alone
        few.frame(view)
        assert np.array_equal(few.depth(view), want)  # the kept frame's
