"""`robolabel demo`: the whole pipeline on the simulator, ending with where to look."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from datasets.png import read_png
from datasets.session import Session
from robolabel import app

runner = CliRunner()


@pytest.mark.slow
def test_demo_runs_every_stage_and_says_where_to_look(tmp_path):
    out = tmp_path / "demo"
    result = runner.invoke(
        app, ["demo", "--out", str(out), "--objects", "crayola_box,envelope", "--rounds", "1"]
    )
    assert result.exit_code == 0, result.output
    assert (out / "session" / "journal.jsonl").is_file()
    # What the demo promises: every label it accepts is right (IoU >= 0.9 with the
    # simulator's exact mask); the textured box is accepted from all 15 views; the 3 mm
    # envelope from every view of the two upper rows of the 3x5 grid; only the lowest row,
    # which sees it nearly edge-on, may be rejected (it is, today: weak evidence).
    s = Session.open(out / "session")
    accepted: dict[str, set[int]] = {"round-000": set(), "round-001": set()}
    for cap in s.object_captures():
        label = json.loads((s.label_dir("demo", cap) / "label.json").read_text())
        if not label["accepted"]:
            continue
        accepted[cap.pass_name].add(cap.view)
        mask = read_png(s.label_dir("demo", cap) / "mask.png", "mask") > 0
        gt = s.read_gt_mask(cap) > 0
        iou = (mask & gt).sum() / (mask | gt).sum()
        assert iou >= 0.9, (cap.pass_name, cap.view, iou)
    assert len(s.object_captures()) == 30
    assert accepted["round-000"] == set(range(15))  # crayola_box
    assert accepted["round-001"] >= set(range(10))  # envelope: rows 0 and 1
    assert (out / "shards" / "index.json").is_file()
    assert (out / "review" / "index.html").is_file()
    assert "review report" in result.output and "index.html" in result.output
    # a second demo into the same folder needs --force, then replaces it
    again = runner.invoke(
        app, ["demo", "--out", str(out), "--objects", "crayola_box", "--rounds", "1"]
    )
    assert again.exit_code == 1 and "--force" in again.output
