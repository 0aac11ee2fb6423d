"""`robolabel demo`: the whole pipeline on the simulator, ending with where to look."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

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
    labels = sorted((out / "session" / "labels" / "demo").glob("round-*/view-*/label.json"))
    assert len(labels) == 30
    accepted = {
        r: sum(json.loads(p.read_text())["accepted"] for p in labels if p.parts[-3] == r)
        for r in ("round-000", "round-001")
    }
    assert accepted["round-000"] == 15  # a textured box: every view is a good label
    # a 3 mm envelope: the lowest row of views sees it nearly edge-on and may be rejected
    assert accepted["round-001"] >= 10
    assert (out / "shards" / "index.json").is_file()
    assert (out / "review" / "index.html").is_file()
    assert "review report" in result.output and "index.html" in result.output
    # a second demo into the same folder needs --force, then replaces it
    again = runner.invoke(
        app, ["demo", "--out", str(out), "--objects", "crayola_box", "--rounds", "1"]
    )
    assert again.exit_code == 1 and "--force" in again.output
