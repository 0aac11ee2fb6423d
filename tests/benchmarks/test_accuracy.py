"""A reduced accuracy benchmark that fails below bounds close to issue 3's targets.

One seed, the original conditions (the ones issue 3 set targets for), one or two objects per
category, five views: about 200 frames (a few minutes on one core). The full benchmark
(`robolabel bench accuracy`) has two seeds and every object; the bounds here sit a little
below its targets because a smaller sample is noisier. The real-sensor conditions of issue
10 have their own reduced run with issue 10's targets; it holds the rejection check too,
because those conditions still give bad frames (fused IoU < 0.8) to reject.
"""

from __future__ import annotations

import pytest

from benchmarks.accuracy import CONDITIONS, bench_accuracy, iou_f
from robot_io.sim.conditions import SENSOR_CONDITIONS

REDUCED_OBJECTS = [
    "envelope",  # thin
    "index_cards",  # thin
    "water_bottle",  # no depth (transparent)
    "black_foam_block",  # no depth, dark
    "soda_can",  # dark / specular
    "cloth",  # deformable
    "dice",  # small
    "cracker_box",  # textured
    "white_box",  # plain
]


def test_iou_f():
    import numpy as np

    a = np.zeros((4, 4), bool)
    b = a.copy()
    assert iou_f(a, b) == (1.0, 1.0)  # both empty
    a[:2] = True
    b[1:3] = True
    assert iou_f(a, b) == (4 / 12, 8 / 16)
    assert iou_f(None, b) == (0.0, 0.0)


ORIGINAL_CONDITIONS = [c for c in CONDITIONS if c not in SENSOR_CONDITIONS]


@pytest.mark.slow
def test_reduced_accuracy_benchmark():
    result = bench_accuracy(
        seed=0, seeds=1, conditions=ORIGINAL_CONDITIONS, objects=REDUCED_OBJECTS, grid="five"
    )
    rows = {r["name"]: r for r in result.rows()}
    assert set(ORIGINAL_CONDITIONS) <= set(rows)
    assert rows["all frames"]["frames"] >= 200
    assert rows["all frames"]["iou_fused"] >= 0.94, rows["all frames"]
    for name, r in rows.items():
        assert r["iou_fused"] >= 0.86, (name, r)
        # fusion is never worse than a single pipeline (a little slack for a small sample)
        assert r["iou_fused"] >= max(r["iou_2d"], r["iou_3d"]) - 0.01, (name, r)
    for name in ("thin", "no_depth", "background moved"):
        r = rows[name]
        assert r["iou_fused"] >= min(r["iou_2d"], r["iou_3d"]) + 0.05, (name, r)
    q = result.quality_score()
    # few frames of these conditions are bad any more (7 today): the rejection check that
    # needs bad frames to mean anything runs on the real-sensor conditions below
    assert q["good_frames"] >= 150 and q["good_rejected"] <= 0.12, q


@pytest.mark.slow
def test_reduced_accuracy_benchmark_real_sensor_conditions():
    """Issue 10's targets on its new conditions: every condition row >= 0.90 fused (a
    little slack for the small sample: 0.88), fused >= each single pipeline."""
    conditions = list(SENSOR_CONDITIONS)
    result = bench_accuracy(
        seed=0, seeds=1, conditions=conditions, objects=REDUCED_OBJECTS, grid="five"
    )
    rows = {r["name"]: r for r in result.rows()}
    assert set(conditions) <= set(rows)
    misses = [
        (name, round(r["iou_fused"], 3), round(max(r["iou_2d"], r["iou_3d"]), 3))
        for name, r in rows.items()
        if r["group"] == "condition"
        and (r["iou_fused"] < 0.88 or r["iou_fused"] < max(r["iou_2d"], r["iou_3d"]) - 0.01)
    ]
    assert not misses, misses
    q = result.quality_score()
    # The rejection check must see bad frames (fused IoU < 0.8) to mean anything: the
    # outside changes, local shadows and the thin and transparent objects seen from the
    # lowest views give 16 of them today. Fewer than 8 fails here: add harder frames
    # rather than let the check pass on none.
    assert q["bad_frames"] >= 8, q
    assert q["bad_rejected"] >= 0.7, q
    assert q["good_frames"] >= 200 and q["good_rejected"] <= 0.12, q
