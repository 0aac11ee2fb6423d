"""A tote seen from above: a plain floor and a large bright object. The image registration
is judged where nothing changed, against what the sensor's noise allows there; a whole-image
correlation (which the object pulls down) rejected 16 of these 20 frames and emptied 5."""

from __future__ import annotations

import pytest

from benchmarks.accuracy import score_session
from collector.runner import collect_sim_session
from labeler.config import LabelerConfig


@pytest.mark.slow
def test_plain_tote_with_large_objects_registers_and_is_accepted(tmp_path):
    path = collect_sim_session(
        tmp_path / "s", workcell="tote", objects=["crayola_box", "envelope"], rounds=1,
        grid="ten", seed=1,
    )  # fmt: skip
    frames = score_session(path, "tote", 0, LabelerConfig())
    assert len(frames) == 20
    summary = [(f.object, f.view, round(f.iou["fused"], 3), f.reason) for f in frames]
    assert all(f.iou["fused"] >= 0.95 for f in frames), summary
    assert sum(f.accepted for f in frames) >= 18, summary
