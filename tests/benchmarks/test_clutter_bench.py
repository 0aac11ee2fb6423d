"""`robolabel bench accuracy --clutter`: the JSON keys the issue names, and the targets on a
cluttered session of every category (slow: one seed of the default bench)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from benchmarks.clutter import (
    BINS,
    ClutterResult,
    InstanceScore,
    bench_clutter,
    check_clutter_targets,
)
from robolabel import app

KEYS = ["clutter.occlusion_0_25.iou", "clutter.occlusion_25_50.iou",
        "clutter.occlusion_50_75.iou", "clutter.mean_iou"]  # fmt: skip


def score(iou: float, occlusion: float, name: str = "dice", label_name: str = "dice"):
    return InstanceScore(0, "round-001", 0, 1, name, label_name, 500, 1000, occlusion, iou, True)


def test_rows_by_occlusion_and_targets_that_can_fail():
    r = ClutterResult([0], ["dice"], [score(0.95, 0.1), score(0.85, 0.3), score(0.5, 0.6)])
    d = r.to_dict()
    assert all(k in d for k in KEYS)
    assert d["clutter.occlusion_0_25.iou"] == 0.95
    assert d["clutter.occlusion_25_50.iou"] == 0.85
    assert d["clutter.mean_iou"] == pytest.approx((0.95 + 0.85 + 0.5) / 3)
    misses = check_clutter_targets(r)
    assert any("mean" in m for m in misses) and any("occlusion_25_50" in m for m in misses)
    wrong = ClutterResult([0], ["dice"], [score(0.99, 0.0, "dice", "eraser")])
    assert any("wrong name" in m for m in check_clutter_targets(wrong))
    assert len(BINS) == 4


@pytest.mark.slow  # ~2 min: one ten-object clutter session of ten views
def test_clutter_bench_meets_the_targets_on_one_seed():
    result = bench_clutter(seed=0, seeds=1)
    fig = result.figures()
    assert fig["instances"] > 300
    assert check_clutter_targets(result) == [], check_clutter_targets(result)
    assert fig["names_right"] == fig["names_total"]


@pytest.mark.slow
def test_clutter_bench_cli_json():
    r = CliRunner().invoke(
        app, ["bench", "accuracy", "--clutter", "--json", "--seeds", "1", "--grid", "two",
              "--objects", "cracker_box,kraft_box,dice"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert all(k in d for k in KEYS)
