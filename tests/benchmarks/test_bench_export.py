"""`robolabel bench export`: runs end to end on a tiny archive and reports what it says."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from robolabel import app


@pytest.mark.slow  # ~20 s: some 20 child processes
def test_bench_export_json_small():
    # Sizes are whole rounds of the 15-frame APC scene.
    r = CliRunner().invoke(
        app,
        [
            "bench",
            "export",
            "--json",
            "--frames",
            "15",
            "--memory-frames",
            "15,30",
            "--shard-size",
            "4",
            "--runs",
            "2",
        ],
    )
    assert r.exit_code == 0, r.output
    result = json.loads(r.output)
    assert result["width"] == 640 and result["height"] == 480
    assert set(result["formats"]) == {
        "hdf5", "hdf5 array", "hdf5 array rgb=none", "webdataset", "bop", "coco"
    }  # fmt: skip
    for name, f in result["formats"].items():
        assert f["frames"] == 15, name
        assert f["fps"] > 0 and f["write_fps"] > 0
        assert len(f["fps_runs"]) == 2, name  # the median of two: their mean (each rounded)
        assert abs(f["fps"] - sum(f["fps_runs"]) / 2) <= 0.1, name
        assert 100_000 < f["bytes_per_frame"] < 3_000_000  # a 640x480 RGB-D frame and its labels
    for name, runs in result["memory"].items():
        assert [v["frames"] for v in runs.values()] == [15, 30, 30], name
        for v in runs.values():
            assert 0 <= v["export_mb"] < 100
    assert set(result["target"]) >= {"hdf5_fps", "met_by_export_fps", "met_by_writer_fps"}
    targets = result["target"]["formats_fps"]
    assert targets == {"bop": 200, "coco": 300, "hdf5": 300, "webdataset": 300}
    assert result["target"]["met_formats_fps"] == {
        f: result["formats"][f]["fps"] >= t for f, t in targets.items()
    }
    # The png layout copies the session's PNGs; the array layout decodes and LZF-compresses
    # them (~10x the CPU time on real frames) into larger shards. Compared per CPU second:
    # wall-clock rates of two runs minutes apart on a shared machine are not comparable.
    png, array = result["formats"]["hdf5"], result["formats"]["hdf5 array"]
    assert png["cpu_fps"] > 2 * array["cpu_fps"]
    assert png["write_cpu_fps"] > 2 * array["write_cpu_fps"]
    assert png["bytes_per_frame"] < 0.9 * array["bytes_per_frame"]
    assert set(result["memory"]) >= {"hdf5", "webdataset"}


def test_bench_export_bad_memory_frames():
    r = CliRunner().invoke(app, ["bench", "export", "--memory-frames", "60"])
    assert r.exit_code == 2
    assert "expected two frame counts like 60,600" in r.output
