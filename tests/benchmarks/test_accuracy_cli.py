"""`robolabel bench accuracy` and `robolabel bench speed` through the CLI, on tiny runs."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from robolabel import app


def test_bench_accuracy_tiny_json():
    result = CliRunner().invoke(
        app,
        ["bench", "accuracy", "--seeds", "1", "--conditions", "nominal", "--objects",
         "envelope,dice", "--json"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    rows = {r["name"]: r for r in data["rows"]}
    assert rows["all frames"]["frames"] == 10 and set(rows) >= {"thin", "small", "nominal"}
    assert rows["all frames"]["iou_fused"] >= 0.9
    assert rows["thin"]["iou_fused"] > rows["thin"]["iou_3d"] + 0.3  # 3D cannot see 3 mm
    assert len(data["frames"]) == 10 and "quality_score" in data and "misses" in data
    # every row carries the round consensus beside the per-view fusion
    assert all("iou_consensus" in r and "rejected_consensus" in r for r in data["rows"])
    assert rows["thin"]["iou_consensus"] >= rows["thin"]["iou_fused"] - 0.01, rows["thin"]
    assert data["quality_score"]["consensus"]["consensus_ms_mean"] > 0


def test_bench_accuracy_table_and_bad_condition():
    runner = CliRunner()
    result = runner.invoke(
        app, ["bench", "accuracy", "--seeds", "1", "--conditions", "nominal", "--objects", "dice"]
    )
    assert result.exit_code == 0, result.output
    out = " ".join(result.output.split())
    assert "fused" in out and "IoU" in out and "quality score" in out
    result = runner.invoke(app, ["bench", "accuracy", "--conditions", "rain"])
    assert result.exit_code != 0 and "unknown condition" in " ".join(result.output.split())


def test_bench_speed_tiny():
    result = CliRunner().invoke(
        app, ["bench", "speed", "--frames", "6", "--reference-frames", "1", "--json"]
    )
    assert result.exit_code == 0, result.output
    r = json.loads(result.stdout)
    assert r["frames"] == 6 and r["width"] == 640 and r["height"] == 480
    assert r["whole_ms"] > r["stages_ms"]["read"] > 0
    # the straightforward method costs more CPU (compared in CPU time, not wall clock)
    assert r["reference_cpu_ms"] > r["whole_cpu_ms"] > 0
    assert {"whole >= 40 fps per core", "whole >= 8x reference"} <= set(r["targets"])
    # the write is inside the end-to-end figure; a row per condition, the reference on the
    # same frames as the fast path
    assert r["end_to_end_ms"] > r["whole_ms"] and r["write_ms"] > 0
    assert set(r["rows"]) >= {"nominal", "moved"}
    for row in r["rows"].values():
        assert row["reference_frames"] == 1 and row["ratio"] > 0 and row["whole_fps"] > 0
    moved = r["rows"]["moved"]
    assert moved["frames"] == 3 and moved["end_to_end_fps"] > 0
    # where the fast path re-aligned, so did the reference, and it labeled what it labeled
    assert moved["reference_aligned_frames"] == 1 and moved["icp_frames"] >= 1
    assert moved["reference_agreement_iou"] > 0.9, moved
    assert r["rows"]["nominal"]["reference_aligned_frames"] == 0
    # the first round (5 views) is whole: its consensus is measured against its labeling
    assert r["consensus_rounds"] == 1 and r["consensus_views_per_round"] == 5
    assert r["consensus_round_cpu_ms"] > 0 and r["consensus_share_cpu"] > 0
    assert "consensus <= 20% of a round's labeling (CPU)" in r["targets"]
    # the most of the rounds' shares (the list is rounded to 4 places)
    assert abs(r["consensus_share_cpu_max"] - max(r["consensus_round_shares_cpu"])) < 1e-4
    assert "consensus <= 20% of every round's labeling (CPU)" in r["targets"]


@pytest.mark.slow  # two own-rig sessions, each view's model built from its own frame: ~1 min
def test_bench_accuracy_own_rig_tiny_json():
    result = CliRunner().invoke(
        app,
        ["bench", "accuracy", "--own-rig", "--conditions", "nominal,lens distortion",
         "--objects", "dice,cracker_box", "--json"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert set(data["own_rig"]) == {"nominal", "lens distortion"}
    assert len(data["frames"]) == 20 and data["objects"] == ["dice", "cracker_box"]
    for cond in ("nominal", "lens distortion"):
        row = data["own_rig"][cond]
        assert data[f"own_rig.{cond}.mean_iou"] == row["mean_iou"]
        assert set(row["objects"]) == {"dice", "cracker_box"}, row
        assert row["min_iou"] <= row["mean_iou"] and 0 <= row["accepted"] <= 1
    # issue 10: a clean pair with intrinsics only reaches fused IoU >= 0.93
    assert data["own_rig"]["nominal"]["mean_iou"] >= 0.93, data["own_rig"]
    assert data["own_rig"]["lens distortion"]["mean_iou"] >= 0.90, data["own_rig"]
    assert data["misses"] == []


def test_own_rig_folder_carries_the_lens_distortion(tmp_path):
    from benchmarks.own_rig import write_own_rig_folder
    from collector.runner import collect_sim_session
    from datasets.importers.images import import_images
    from datasets.session import Session
    from robot_io.sim.conditions import SENSOR_CONDITIONS

    sim = Session.open(collect_sim_session(
        tmp_path / "sim", objects=["dice"], grid="five",
        camera_options=SENSOR_CONDITIONS["lens distortion"]["camera"]))  # fmt: skip
    names = write_own_rig_folder(sim, tmp_path / "rig")
    own = Session.open(import_images(tmp_path / "rig", tmp_path / "own"))
    assert any(sim.intrinsics.dist)
    assert list(own.intrinsics.dist) == list(sim.intrinsics.dist)
    assert not own.camera_poses_known and own.workcell_pose is None
    frames = own.meta["source"]["frames"]
    assert sorted(names) == sorted(frames[str(v)] for v in range(len(names)))
    c = own.object_captures()[0]
    truth = sim.read_frame(sim.get(*names[frames[str(c.view)]]))
    assert abs(own.read_frame(c).depth - truth.depth).max() < 1e-4  # 0.1 mm units
