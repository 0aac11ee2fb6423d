"""Intrinsics from the station images of the simulated rig (a distorted camera, sensor noise
on), the camera file, and `robolabel calibrate intrinsics` with bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from calibration.errors import CalibrationError
from calibration.intrinsics import read_camera_file
from calibration.procedures import images_of_run, intrinsics_from_images
from robolabel import app

runner = CliRunner()


def test_intrinsics_match_the_truth(station_run, board, rig):
    result = intrinsics_from_images(images_of_run(station_run), board)
    K, truth = result.intrinsics, rig["intrinsics"]
    assert abs(K.fx / truth.fx - 1) < 0.002 and abs(K.fy / truth.fy - 1) < 0.002
    assert abs(K.cx - truth.cx) < 1.0 and abs(K.cy - truth.cy) < 1.0
    # the distortion itself: where it matters, at the image's corners
    corners = np.array([[0, 0], [639, 0], [0, 479], [639, 479]], np.float64)
    ours = cv2.undistortPoints(corners.reshape(-1, 1, 2), K.K, K.D).reshape(-1, 2)
    real = cv2.undistortPoints(corners.reshape(-1, 1, 2), truth.K, truth.D).reshape(-1, 2)
    assert np.abs(ours - real).max() * truth.fx < 1.5  # pixels
    assert result.rms_px < 0.2 and result.coverage > 0.8 and not result.warnings
    assert len(result.per_image) == len(station_run.journaled())


def _image_folder(run, folder, extra_blank: int = 0):
    folder.mkdir()
    for name, img in images_of_run(run)[:8]:
        sid = name.split()[1]
        cv2.imwrite(str(folder / f"img-{int(sid):02d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    for k in range(extra_blank):
        cv2.imwrite(str(folder / f"blank-{k}.png"), np.full((480, 640, 3), 90, np.uint8))
    return folder


def test_calibrate_intrinsics_from_a_folder(station_run, tmp_path):
    folder = _image_folder(station_run, tmp_path / "imgs")
    board = tmp_path / "board.json"
    station_run.board.save(board)
    out = tmp_path / "camera.json"
    result = runner.invoke(app, ["calibrate", "intrinsics", "--board", str(board), "--images",
                                 str(folder), "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    K, record = read_camera_file(out)
    assert record["rms_px"] < 0.3 and len(record["per_image"]) == 8
    assert record["per_image"][0]["image"].endswith("img-00.png")
    # the camera file is what `import images --camera` and `collect --intrinsics` read
    assert K.width == 640 and len(K.dist) == 5 and K.distorted


def test_board_missing_in_some_images_is_listed_and_nothing_written(station_run, tmp_path):
    folder = _image_folder(station_run, tmp_path / "imgs", extra_blank=2)
    board = tmp_path / "board.json"
    station_run.board.save(board)
    out = tmp_path / "camera.json"
    args = ["calibrate", "intrinsics", "--board", str(board), "--images", str(folder),
            "--out", str(out)]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 1
    line = result.output.strip()
    assert "board not found in 2 of 10 images" in line and "blank-0.png" in line
    assert "blank-1.png" in line and "Traceback" not in line
    assert not out.exists()
    result = runner.invoke(app, [*args, "--skip-unusable"])
    assert result.exit_code == 0, result.output
    assert len(json.loads(out.read_text())["skipped"]) == 2


def test_too_few_images_and_low_coverage(station_run, board):
    images = images_of_run(station_run)
    with pytest.raises(CalibrationError, match="at least 5 images with a usable board, got 3"):
        intrinsics_from_images(images[:3], board)
    centered = [images[i] for i in range(9)]  # stations 0-8 keep the board mid-image
    result = intrinsics_from_images(centered, board)
    assert result.coverage < 0.6
    assert any("cover" in w for w in result.warnings)


def test_bad_camera_files(tmp_path):
    p = tmp_path / "camera.json"
    p.write_text(json.dumps({"schema": "robolabel.camera/1", "width": 640, "height": 480,
                             "K": [[1, 0], [0, 1]]}))  # fmt: skip
    with pytest.raises(CalibrationError, match="unusable intrinsics"):
        read_camera_file(p)
    p.write_text(json.dumps({"schema": "robolabel.hand_eye/1"}))
    with pytest.raises(CalibrationError, match="expected a camera file"):
        read_camera_file(p)


def test_hand_held_capture_from_a_realsense_recording(station_run, tmp_path):
    """`calibrate intrinsics --camera realsense` without an arm: one frame per Enter, here
    from a .db3 written with librealsense holding the board images of the station run."""
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 (the RealSense SDK) is not installed")
    from robot_io.backends.rs_recording import write_rs_recording

    images = [img for _, img in images_of_run(station_run)][:8]
    K = station_run.intrinsics
    depth = np.full((len(images), K.height, K.width), 500, np.uint16)
    bag = write_rs_recording(tmp_path / "board.db3", depth, np.stack(images), K.pinhole, K.pinhole)
    board = tmp_path / "board.json"
    station_run.board.save(board)
    out = tmp_path / "camera.json"
    result = runner.invoke(
        app,
        ["calibrate", "intrinsics", "--board", str(board), "--camera", "realsense",
         "--camera-file", str(bag), "--frames", "8", "--out", str(out)],
        input="\n" * 8,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert result.output.count("hold the board still") == 8
    K_est, record = read_camera_file(out)
    assert len(record["per_image"]) == 8 and record["source"].endswith("camera-stations")
    assert sorted(p.name for p in (tmp_path / "camera-stations").iterdir())[0] == "frame-00.png"
    assert abs(K_est.fx / station_run.intrinsics.fx - 1) < 0.01
