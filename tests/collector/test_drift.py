"""A workcell that slides 1 cm after the background pass: the drift check measures it, marks
the rounds taken after it, and the labels of those rounds use the re-captured background."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from collector.drift import DriftConfig
from datasets.session import BACKGROUND, Session
from robolabel import app

runner = CliRunner()


def test_a_1cm_slide_is_measured_marked_and_labeled_against_the_recapture(tmp_path):
    out = tmp_path / "s"
    result = runner.invoke(app, [
        "collect", "--objects", "crayola_box,kraft_box,white_box", "--grid", "center",
        "--auto-place", "--drift-every", "1", "--inject", "shift@1=0.01", "--out", str(out),
    ])  # fmt: skip
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "drift check background-001: the workcell moved 0." in text
    assert "drift check background-002: the workcell moved 10." in text
    s = Session.open(out)
    assert s.background_passes() == [BACKGROUND, "background-001", "background-002",
                                      "background-003"]  # fmt: skip
    drift = {e["pass"]: e for e in s.events_of("drift")}
    assert drift["background-001"]["drift_m"] < 0.002 and not drift["background-001"]["beyond"]
    for p, marked in (("background-002", "round-001"), ("background-003", "round-002")):
        e = drift[p]
        assert abs(e["drift_m"] - 0.01) < 0.0015, e  # 1 cm measured to better than 1.5 mm
        (view,) = e["views"].values()
        t = np.array(view["translation_m"])
        # along the workcell's x axis (world x here), seen in the image as a shift too
        assert abs(t[0] - 0.01) < 0.0015 and np.hypot(t[1], t[2]) < 0.002, t
        assert abs(view["shift_px"][0]) > 3.0
        assert e["beyond"] and e["marked_rounds"] == [marked]
    assert s.drift_marked_rounds() == {"round-001": "background-002", "round-002": "background-003"}
    assert s.background_for("round-000", 7).pass_name == BACKGROUND  # before the slide
    assert s.background_for("round-001", 7).pass_name == "background-002"
    assert s.background_for("round-002", 7).pass_name == "background-003"

    labeled = runner.invoke(app, ["label", str(out), "--run", "r"])
    assert labeled.exit_code == 0, labeled.output
    s = Session.open(out)
    for cap in s.object_captures():
        inputs = json.loads((s.label_dir("r", cap) / "label.json").read_text())["provenance"][
            "inputs"
        ]
        used = s.background_for(cap.pass_name, cap.view)
        assert inputs["background_color"] == used.sha256["color"]
    first = s.background(7).sha256["color"]
    marked = [c for c in s.object_captures() if c.pass_name in s.drift_marked_rounds()]
    assert len(marked) == 2
    for cap in marked:
        inputs = json.loads((s.label_dir("r", cap) / "label.json").read_text())["provenance"]
        assert inputs["inputs"]["background_color"] != first


def test_drift_plan_and_views():
    cfg = DriftConfig(every_rounds=2)
    assert cfg.recapture_after(5) == [2, 4, 5] and cfg.recapture_after(4) == [2, 4]
    assert DriftConfig(at_end=False).recapture_after(3) == []
    assert cfg.pick_views(list(range(15))) == [0, 7, 14]
    assert DriftConfig(views=[3]).pick_views([0, 3, 7]) == [3]
