"""A session collected from a RealSense recording through pyrealsense2 playback, with the
operator prompted (a real camera cannot place objects)."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from datasets.session import Session
from robolabel import app
from robot_io.types import Intrinsics

pytest.importorskip(
    "pyrealsense2", reason="pyrealsense2 is installed by `make setup` (extra 'realsense')"
)
from robot_io.backends.rs_recording import write_rs_recording  # noqa: E402

runner = CliRunner()


def test_collect_from_a_realsense_recording(tmp_path):
    n, K = 16, Intrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
    rng = np.random.default_rng(0)
    color = rng.integers(0, 256, (n, K.height, K.width, 3), dtype=np.uint8)
    depth = rng.integers(300, 1100, (n, K.height, K.width), dtype=np.uint16)  # 1 mm units
    recording = write_rs_recording(
        tmp_path / "rec.db3", depth, color, K, K, depth_scale=0.001, fps=30
    )

    out = tmp_path / "s"
    args = [
        "collect",
        "--camera",
        "realsense",
        "--camera-file",
        str(recording),
        "--objects",
        "mug",
        "--grid",
        "five",
        "--out",
        str(out),
    ]
    result = runner.invoke(app, args, input="\n\n\n")
    assert result.exit_code == 0, result.output
    assert "Empty the workcell" in result.output and "place mug" in result.output
    assert "background-001: take every object out" in result.output  # the drift check

    s = Session.open(out)
    assert s.intrinsics == K
    assert s.meta["simulated"] is False
    caps = s.captures()
    assert len(caps) == 10 + 3
    # frames arrive in recording order, pixel-exact; the session's first frame was checked
    # against a second read (its blur reference), so frame 1 is not journaled
    for i, cap in zip([0, *range(2, 14)], caps, strict=True):
        frame = s.read_frame(cap)
        np.testing.assert_array_equal(frame.color, color[i])
        np.testing.assert_allclose(frame.depth, depth[i] * 0.001, atol=s.depth_scale / 2 + 1e-7)


def test_auto_place_needs_the_simulated_camera(tmp_path):
    K = Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    recording = write_rs_recording(
        tmp_path / "rec.db3",
        np.full((2, 48, 64), 500, np.uint16),
        np.zeros((2, 48, 64, 3), np.uint8),
        K,
        K,
    )
    args = [
        "collect",
        "--camera",
        "realsense",
        "--camera-file",
        str(recording),
        "--objects",
        "mug",
        "--auto-place",
        "--out",
        str(tmp_path / "s"),
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 1
    assert "--auto-place needs the simulated camera" in result.output
    assert not (tmp_path / "s").exists()  # refused before anything was written
