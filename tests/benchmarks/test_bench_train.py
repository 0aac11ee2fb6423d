"""bench train at a reduced size (slow): every JSON key, and figures with bounds that can fail."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from robolabel import app

pytest.importorskip("torch")

# one object of every bench accuracy category
OBJECTS = "cracker_box,white_box,envelope,water_bottle,soda_can,cloth,dice"


@pytest.mark.slow
def test_bench_train_reduced(tmp_path):
    args = ["bench", "train", "--json", "--train-sessions", "3", "--test-sessions", "1",
            "--objects", OBJECTS, "--epochs", "8", "--size", "128x96"]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout[r.stdout.index("{") :])
    for key in ("auto", "gt"):
        assert 0.0 <= out[key]["f_score"] <= 1.0
    assert out["ratio"] == pytest.approx(out["auto"]["f_score"] / out["gt"]["f_score"])
    assert set(out["rows"]) == {
        "thin",
        "no_depth",
        "dark_specular",
        "deformable",
        "small",
        "textured",
        "plain",
    }
    for row in out["rows"].values():
        assert set(row) >= {"auto_f", "gt_f", "frames"} and row["frames"] > 0
    assert set(out["data_fraction"]) == {"0.1", "1.0"}
    assert out["data_fraction"]["1.0"]["auto_f"] == out["auto"]["f_score"]
    assert (
        out["data_fraction"]["0.1"]["frames"]
        < out["data_fraction"]["1.0"]["frames"]
        == out["frames"]
    )
    assert out["train_s"] > 0 and out["train_cpu_s"] > 0 and out["frames"] > 50
    assert out["real_apc2016"]["frames"] == 15 and 0.0 <= out["real_apc2016"]["f_score"] <= 1.0
    assert out["setup"]["resolution"] == "128x96" and out["setup"]["epochs"] == 8
    # even this small, a network trained on ground truth finds the objects, and one trained on
    # the auto-labels comes close
    assert out["gt"]["f_score"] > 0.6, out["gt"]
    assert out["ratio"] > 0.85, out["ratio"]
