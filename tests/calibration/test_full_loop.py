"""The whole simulated calibration loop against the simulator's truth (benchmarks.calibration,
what `robolabel bench calibration` prints), and a distorted camera labeling as well as an
undistorted one."""

from __future__ import annotations

import pytest

from benchmarks.calibration import OBJECTS, TARGETS, bench_calibration


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_calibrated_rig_meets_every_target(tmp_path):
    r = bench_calibration(seed=0, workcell="tote", workdir=tmp_path)
    assert set(r["targets"]) == set(TARGETS)
    missed = {k: v for k, v in r["targets"].items() if not v["met"]}
    assert not missed, missed
    assert r["stations"] >= 12
    assert set(r["hand_eye"]["methods"]) == {"tsai", "park", "horaud", "andreff", "daniilidis"}
    assert r["session"]["frames"] >= 40
    assert r["session"]["accepted_frames"] >= 30  # the paired figure compares enough frames
    assert r["spread"]["truth"]["warnings"] == [] and r["spread"]["calibrated"]["warnings"] == []


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_distorted_camera_labels_as_well_as_an_undistorted_one(tmp_path):
    from benchmarks.accuracy import score_session
    from collector.runner import collect_sim_session
    from labeler.config import LabelerConfig

    means = {}
    for name, dist in (
        ("pinhole", (0, 0, 0, 0, 0)),
        ("distorted", (0.08, -0.15, 0.001, -0.0008, 0.05)),
    ):
        path = collect_sim_session(tmp_path / name, workcell="shelf_bin", objects=list(OBJECTS),
                                   grid="five", seed=4, camera_options={"dist": list(dist)})  # fmt: skip
        scores = score_session(path, name, 4, LabelerConfig())
        means[name] = sum(s.iou["fused"] for s in scores) / len(scores)
    assert abs(means["distorted"] - means["pinhole"]) < 0.02, means
