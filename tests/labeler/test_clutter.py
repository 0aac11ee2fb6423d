"""Clutter rounds labeled into instances (labeler.clutter) on simulated clutter sessions:
per-instance accuracy against the simulator, names, occlusion records, and the bad input
of an operator who removed or moved an earlier object (the round rejected, the session
going on)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from benchmarks.clutter import score_clutter_session
from collector.runner import collect_sim_session
from datasets.session import Session
from labeler.clutter import label_clutter_round
from labeler.config import LabelerConfig
from labeler.run import label_session
from labeler.session_backgrounds import SessionBackgrounds
from robolabel import app

OBJECTS = ["cracker_box", "kraft_box", "tea_box", "soda_can"]


@pytest.fixture(scope="module")
def labeled(tmp_path_factory):
    out = tmp_path_factory.mktemp("clutter-label") / "s"
    collect_sim_session(out, workcell="tote", objects=OBJECTS, grid="two", seed=5, clutter=True)
    summary = label_session(out, run="r1", overlays=False)
    return out, summary


@pytest.fixture(scope="module")
def disturbed(tmp_path_factory):
    out = tmp_path_factory.mktemp("clutter-bad") / "s"
    objects = [*OBJECTS, "book"]
    collect_sim_session(out, workcell="tote", objects=objects, grid="two", seed=6, clutter=True,
                        operator_mistakes="remove@1,move@3")  # fmt: skip
    return out, label_session(out, run="r1", overlays=False)


def label_json(path, pass_name, view, run="r1"):
    return json.loads(
        (path / "labels" / run / pass_name / f"view-{view:02d}" / "label.json").read_text()
    )


def test_every_instance_matches_the_simulator_and_is_named(labeled):
    path, _ = labeled
    scores = [s for s in score_clutter_session(path, 5, "r1") if s.visible_px >= 100]
    assert len(scores) >= 16  # 2 views x (1 + 2 + 3 + 4) instances, nearly all visible
    assert all(s.label_name == s.name for s in scores)
    assert np.mean([s.iou for s in scores]) >= 0.9
    below_half = [s.iou for s in scores if s.occlusion < 0.5]
    assert np.mean(below_half) >= 0.9
    assert min(below_half) > 0.6


def test_label_json_lists_instances_with_pixels_and_occlusion(labeled):
    path, _ = labeled
    s = Session.open(path)
    for r in range(len(OBJECTS)):
        for c in s.captures(f"round-{r:03d}"):
            d = label_json(path, c.pass_name, c.view)
            assert [o["name"] for o in d["objects"]] == OBJECTS[: r + 1]
            assert [o["value"] for o in d["objects"]] == list(range(1, r + 2))
            new = d["objects"][-1]
            assert new["new"] and new["occlusion"] == 0.0
            mask = cv2.imread(
                str(path / "labels/r1" / c.pass_name / f"view-{c.view:02d}/mask.png"), 0
            )
            for o in d["objects"]:
                assert o["pixels"] == int((mask == o["value"]).sum())
                if o["placed_pixels"]:
                    assert o["occlusion"] == pytest.approx(
                        max(0.0, 1 - o["pixels"] / o["placed_pixels"]), abs=1e-4
                    )
            assert d["clutter"]["new"] == OBJECTS[r]
            assert d["clutter"]["before"] == ("background" if r == 0 else f"round-{r - 1:03d}")


def test_new_objects_take_over_the_pixels_they_cover(labeled):
    path, _ = labeled
    s = Session.open(path)
    handed = 0
    for p in s.round_passes()[1:]:
        for c in s.captures(p):
            handed += sum(label_json(path, p, c.view)["clutter"].get("handed_over_px", {}).values())
    assert handed > 500


def test_a_current_round_is_not_labeled_again(labeled):
    path, _ = labeled
    s = Session.open(path)
    cfg = LabelerConfig()
    results = label_clutter_round(
        s, "round-002", SessionBackgrounds(s, cfg), cfg, path / "labels" / "r1"
    )
    assert results and all(r.skipped for r in results)


def test_removed_or_moved_earlier_object_rejects_the_round_and_the_session_goes_on(disturbed):
    path, summary = disturbed
    s = Session.open(path)
    by_pass = {}
    for r in summary.results:
        by_pass.setdefault(r.pass_name, []).append(r)
    for bad in ("round-001", "round-003"):
        assert all(not r.accepted for r in by_pass[bad])
        assert all("removed or moved" in r.reason for r in by_pass[bad])
    for good in ("round-002", "round-004"):
        assert not any("removed or moved" in (r.reason or "") for r in by_pass[good])
    # the round after the removal is labeled on the scene as it is: its new object is right
    scores = [x for x in score_clutter_session(path, 6, "r1") if x.pass_name == "round-002"]
    new = [x for x in scores if x.value == 3 and x.visible_px >= 100]
    assert new and np.mean([x.iou for x in new]) >= 0.9
    assert s.round_info("round-001")["note"].startswith("simulated operator mistake: remove")
    victim = s.round_info("round-001")["note"].rsplit(" ", 1)[-1]
    v = [x for x in scores if x.name == victim]
    assert v and all(x.visible_px == 0 for x in v)  # truth: it is gone
    d = label_json(path, "round-002", s.captures("round-002")[0].view)
    assert [o["pixels"] for o in d["objects"] if o["name"] == victim] == [0]  # and in the label


def test_label_cli_reports_the_rejected_round(disturbed, tmp_path):
    path, _ = disturbed
    r = CliRunner().invoke(app, ["label", str(path), "--run", "r2"])
    assert r.exit_code == 0, r.output
    assert "removed or moved" in r.output


def test_relabel_refuses_a_clutter_session_with_one_line(labeled):
    path, _ = labeled
    r = CliRunner().invoke(app, ["relabel", str(path), "--run", "x", "--workers", "1"])
    assert r.exit_code != 0
    assert "robolabel label" in r.output and "Traceback" not in r.output
    assert not (path / "labels" / "x").exists()


def test_views_are_rejected_one_by_one_below_the_round_share(disturbed, monkeypatch):
    import labeler.clutter as clutter

    path, _ = disturbed
    monkeypatch.setattr(clutter, "GONE_VIEWS", 1.01)  # no round is rejected as a whole
    summary = label_session(path, run="one-by-one", overlays=False)
    bad = [r for r in summary.results if r.pass_name == "round-001"]
    assert bad and all("removed or moved" in r.reason for r in bad)  # each view shows it
