"""`robolabel bench real-pair`: the real ARC pair's framings through the CLI, and the
framings' geometry (the regions move with the pixels)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from benchmarks.real_pair import ARC, FRAMINGS, Framing
from robolabel import app


def test_bench_real_pair_json_and_table():
    runner = CliRunner()
    result = runner.invoke(
        app, ["bench", "real-pair", "--framings", "whole pair,columns 0-540", "--json"]
    )
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert list(data["framings"]) == ["whole pair", "columns 0-540"]
    whole = data["framings"]["whole pair"]
    assert whole["accepted"] and whole["items_min"] >= 0.5 and whole["empty_max"] <= 0.05
    assert set(whole["items"]) >= {"yellow box", "wine glass in a bag"}
    assert "floor outside, left" in whole["empty"]
    result = runner.invoke(app, ["bench", "real-pair", "--framings", "whole pair"])
    assert result.exit_code == 0 and "whole pair" in " ".join(result.output.split())
    result = runner.invoke(app, ["bench", "real-pair", "--framings", "fisheye"])
    assert result.exit_code != 0 and "known: whole pair" in " ".join(result.output.split())


def test_framings_are_picked_by_name_commas_and_all():
    """Two framings' names hold a comma: the comma list still picks each whole."""
    from benchmarks.cli import split_names

    known = [f.name for f in FRAMINGS]
    spec = "rows 40-440, columns 40-600,whole pair, a grey tote, no depth in the lowest 30 rows"
    assert split_names(spec, known) == [
        "rows 40-440, columns 40-600", "whole pair", "a grey tote, no depth in the lowest 30 rows"
    ]  # fmt: skip
    assert split_names("a grey tote", known) == ["a grey tote"]
    with pytest.raises(ValueError, match="'fisheye'"):
        split_names("whole pair,fisheye,2x", known)


def test_a_framing_moves_the_regions_and_the_camera_with_the_pixels(tmp_path):
    """Scaled, cut and turned: a region's mask still covers the same pixels of the scene,
    and K projects the scene pixel's ray (in the turned camera's frame) where it went."""
    color = cv2.imread(str(ARC / "test-image.color.png"))
    whole = Framing("whole pair").regions()["items"]["yellow box"]
    mean = color[whole].mean(axis=0)
    framings = [Framing(f"t{n}", scale=2.0, rows=(100, 960), turns=n) for n in (1, 2, 3)]
    for f in [*framings, Framing("c", cols=(80, 560))]:
        rig = f.write_rig(tmp_path / f.name)
        framed = cv2.imread(str(rig / "tote.color.png"))
        box = f.regions()["items"]["yellow box"]
        assert framed.shape[:2] == box.shape
        assert np.abs(framed[box].mean(axis=0) - mean).max() < 3  # the same pixels
        K0 = np.loadtxt(ARC / "test-camera-intrinsics.txt")
        K = np.loadtxt(tmp_path / f.name / "K.txt")
        ray = np.linalg.inv(K0) @ [300.0, 470.0, 1.0]  # the scene's pixel (300, 470) ...
        r0, c0 = (f.rows or (0,))[0], (f.cols or (0,))[0]
        x, y = (300 + 0.5) * f.scale - 0.5 - c0, (470 + 0.5) * f.scale - 0.5 - r0
        h = ((f.rows or (0, f.shape[0]))[1] - r0, (f.cols or (0, f.shape[1]))[1] - c0)
        for _ in range(f.turns):  # the image turned a quarter clockwise, the camera with it
            ray = np.array([-ray[1], ray[0], ray[2]])
            x, y = h[0] - 1 - y, x
            h = h[::-1]
        u, v, w = K @ ray
        assert np.allclose([u / w, v / w], [x, y], atol=1e-6)  # ... lands where it went
    assert len({f.name for f in FRAMINGS}) == len(FRAMINGS)


def test_a_framing_through_a_lens_moves_the_pixels_as_its_camera_file_says(tmp_path):
    """With barrel distortion the same pixels are the yellow box's, and they lie where the
    camera file's K and dist project their rays (cv2.projectPoints)."""
    color = cv2.imread(str(ARC / "test-image.color.png"))
    whole = Framing("whole pair").regions()["items"]["yellow box"]
    f = Framing("d", dist=(-0.25, 0.1, 0.0, 0.0, 0.0))
    rig = f.write_rig(tmp_path)
    camera = json.loads(f.camera_file(tmp_path).read_text())
    assert camera["dist"] == [-0.25, 0.1, 0.0, 0.0, 0.0] and camera["width"] == 640
    framed = cv2.imread(str(rig / "tote.color.png"))
    box = f.regions()["items"]["yellow box"]
    assert np.abs(framed[box].mean(axis=0) - color[whole].mean(axis=0)).max() < 3
    K0 = np.loadtxt(ARC / "test-camera-intrinsics.txt")
    ys, xs = np.nonzero(whole)
    ray = np.linalg.inv(K0) @ [xs.mean(), ys.mean(), 1.0]
    uv, _ = cv2.projectPoints(ray[None], np.zeros(3), np.zeros(3), np.array(camera["K"]),
                              np.array(camera["dist"]))  # fmt: skip
    ys, xs = np.nonzero(box)
    assert np.hypot(*(uv.ravel() - [xs.mean(), ys.mean()])) < 1.5  # px (the box's own warp)
    assert np.hypot(*(uv.ravel() - ray[:2] * K0[0, 0] - K0[:2, 2])) > 5  # it moved (8 px)
