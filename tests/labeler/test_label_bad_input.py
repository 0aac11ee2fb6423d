"""Bad input: each case gives a clear reason, the frame is rejected, the run goes on."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from datasets.png import depth_to_png16, write_png
from datasets.session import Session
from labeler.background import load_background_model
from labeler.config import LabelerConfig
from labeler.label import label_frame
from labeler.run import label_session
from robot_io.poses import make_pose
from robot_io.types import Intrinsics, RGBDFrame


@pytest.fixture
def frames(sim_session):
    s = Session.open(sim_session)
    cfg = LabelerConfig()
    model = load_background_model(s, cfg)
    c = s.get("round-000", 7)
    return s, cfg, model, s.read_frame(c), s.read_frame(s.background(7))


def test_good_frame_is_accepted(frames):
    s, cfg, model, frame, bg = frames
    label = label_frame(frame, bg, model, cfg)
    gt = s.read_gt_mask(s.get("round-000", 7)) > 0
    iou = ((label.mask > 0) & gt).sum() / ((label.mask > 0) | gt).sum()
    assert label.accepted and label.reason is None and iou > 0.9


def test_missing_background_frame(frames):
    _, cfg, model, frame, _ = frames
    label = label_frame(frame, None, model, cfg)
    assert not label.accepted and label.quality == 0.0
    assert "background frame" in label.reason and "missing" in label.reason
    assert label.mask is not None and label.mask.shape == frame.depth.shape  # 3D-only mask


def test_resolution_mismatch(frames):
    _, cfg, model, frame, bg = frames
    K = bg.intrinsics
    half = Intrinsics(K.width // 2, K.height // 2, K.fx / 2, K.fy / 2, K.cx / 2, K.cy / 2)
    small = RGBDFrame(
        np.ascontiguousarray(bg.color[::2, ::2]), np.ascontiguousarray(bg.depth[::2, ::2]), half,
        bg.T_world_camera,
    )  # fmt: skip
    label = label_frame(frame, small, model, cfg)
    assert not label.accepted
    assert "resolution mismatch" in label.reason and "640x480" in label.reason
    assert "320x240" in label.reason


def test_intrinsics_mismatch(frames):
    _, cfg, model, frame, bg = frames
    other = dataclasses.replace(bg.intrinsics, fx=bg.intrinsics.fx * 1.05)
    wrong = RGBDFrame(bg.color, bg.depth, other, bg.T_world_camera)
    label = label_frame(frame, wrong, model, cfg)
    assert not label.accepted and "intrinsics mismatch" in label.reason


def test_all_zero_depth(frames):
    _, cfg, model, frame, bg = frames
    blind = RGBDFrame(
        frame.color, np.zeros_like(frame.depth), frame.intrinsics, frame.T_world_camera
    )
    label = label_frame(blind, bg, model, cfg)
    assert not label.accepted and "all zeros" in label.reason


def test_icp_not_converged(frames):
    _, cfg, model, frame, bg = frames
    cfg = dataclasses.replace(cfg, pipeline3d=dataclasses.replace(cfg.pipeline3d, icp="always"))
    off = RGBDFrame(
        frame.color, frame.depth, frame.intrinsics,
        make_pose(t=[0.0, 0.0, 0.15]) @ frame.T_world_camera,  # pose 15 cm off
    )  # fmt: skip
    label = label_frame(off, bg, model, cfg)
    assert not label.accepted
    assert "ICP" in label.reason and ("converge" in label.reason or "refused" in label.reason)


def _drop_journal_line(session: Path, pass_name: str, view: int) -> None:
    lines = (session / "journal.jsonl").read_text().splitlines()
    keep = [
        ln for ln in lines
        if not (json.loads(ln)["pass"] == pass_name and json.loads(ln)["view"] == view)
    ]  # fmt: skip
    assert len(keep) == len(lines) - 1
    (session / "journal.jsonl").write_text("\n".join(keep) + "\n")


def _zero_depth(session: Path, pass_name: str, view: int) -> None:
    """Overwrite a capture's depth with zeros and journal the new file's sha256 (a sensor
    that returned nothing, not a corrupt file)."""
    s = Session.open(session)
    c = s.get(pass_name, view)
    sha = write_png(
        session / c.files["depth"], depth_to_png16(np.zeros((480, 640), np.float32), s.depth_scale)
    )
    lines = []
    for ln in (session / "journal.jsonl").read_text().splitlines():
        d = json.loads(ln)
        if d["pass"] == pass_name and d["view"] == view:
            d["sha256"]["depth"] = sha
        lines.append(json.dumps(d))
    (session / "journal.jsonl").write_text("\n".join(lines) + "\n")


def test_run_goes_on_past_bad_frames(sim_session):
    _drop_journal_line(sim_session, "background", 4)
    _zero_depth(sim_session, "round-001", 0)
    summary = label_session(sim_session, run="r1")
    by_key = {(r.pass_name, r.view): r for r in summary.results}
    assert len(by_key) == 10 and not summary.bad_inputs
    for pass_name in ("round-000", "round-001"):
        r = by_key[(pass_name, 4)]
        assert not r.accepted and "background frame" in r.reason
    assert not by_key[("round-001", 0)].accepted
    assert "all zeros" in by_key[("round-001", 0)].reason
    assert summary.accepted >= 5  # the others are labeled
    # the reasons are in label.json
    lj = json.loads((sim_session / "labels/r1/round-001/view-00/label.json").read_text())
    assert lj["accepted"] is False and "all zeros" in lj["reason"]
    lj = json.loads((sim_session / "labels/r1/round-000/view-04/label.json").read_text())
    assert lj["accepted"] is False and "background frame" in lj["reason"]


def test_cli_prints_reasons_and_goes_on(sim_session):
    from robolabel import app

    _zero_depth(sim_session, "round-000", 7)
    result = CliRunner().invoke(app, ["label", str(sim_session), "--run", "cli"])
    assert result.exit_code == 0, result.output
    out = " ".join(result.output.split())
    assert "rejected round-000 view-07" in out and "all zeros" in out
    assert "labeled 10 frames" in out and "overlays" in out


def test_background_frame_of_another_viewpoint(frames):
    s, cfg, model, frame, _ = frames
    other = s.read_frame(s.background(0))  # the frame is of view 7
    label = label_frame(frame, other, model, cfg)
    assert not label.accepted
    assert "does not match this view" in label.reason and "another viewpoint" in label.reason


def test_background_frame_with_an_object_in_it(frames):
    s, cfg, model, _, _ = frames
    # round-000 (crayola_box placed) as the "background" of round-001 (the envelope): where
    # the box stood, the frame now sees the floor behind it
    frame = s.read_frame(s.get("round-001", 7))
    label = label_frame(frame, s.read_frame(s.get("round-000", 7)), model, cfg)
    assert not label.accepted
    assert "gone in the frame" in label.reason and "left in the workcell" in label.reason


def test_workcell_behind_the_camera(frames):
    _, cfg, model, frame, bg = frames
    behind = dataclasses.replace(
        model, T_world_workcell=frame.T_world_camera @ make_pose(t=[0.0, 0.0, -1.0])
    )
    label = label_frame(frame, bg, behind, cfg)
    assert not label.accepted and "behind the camera" in label.reason


def test_a_receding_depth_where_the_background_continues_its_surface_left_nothing():
    """What a removed object uncovers lay behind it: the background frame showed the object
    there, nearer than the surface around. A transparent object's refraction reads beyond
    a surface the background frame shows continuing: the simulator's water bottle, read
    6 cm behind the bin's floor, made 0.5-0.8 % of a view look like something left in the
    background pass (the frame was rejected)."""
    from labeler.config import LabelerConfig
    from labeler.left_in_background import stood_there

    rows = np.linspace(0.6, 0.9, 60, dtype=np.float32)[:, None]
    bg = np.repeat(rows, 80, axis=1)  # the background frame: a floor seen obliquely ...
    bg[10:20, 10:20] -= 0.1  # ... with a box left on it
    region = np.zeros((60, 80), bool)  # where the frame's depth receded: the box gone ...
    region[10:20, 10:20] = region[30:45, 40:55] = True  # ... and a glass read behind
    there = stood_there(region, bg, (0.001, 0.002), LabelerConfig())
    assert there[10:20, 10:20].all()
    assert not there[30:45, 40:55].any()
