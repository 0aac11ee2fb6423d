"""Board detection on rendered images (the simulator's board, with blur and noise), its pose,
and the diagnosis of a board file that does not match the images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.board import BoardSpec
from calibration.detection import board_pose, detect_board, diagnose
from calibration.errors import CalibrationError
from calibration.procedures import detect_all
from robot_io.poses import invert, look_at, rotation_angle
from robot_io.sim.camera import SimCamera

DIST = (0.08, -0.15, 0.001, -0.0008, 0.05)


def render(board: BoardSpec, eye, dist=(0, 0, 0, 0, 0), target=(0.02, 0.52, -0.25), **options):
    """A frame of the board lying in the tote, seen from `eye` (world, m), and the truth:
    the corners' true pixel positions by id and T_camera_board."""
    cam = SimCamera(workcell="tote", board=board.to_dict(), dist=dist, **options)
    with cam:
        T = look_at(eye, target, [0, 1, 0])
        cam.set_pose(T)
        frame = cam.read()
        T_cb = invert(T) @ cam.world.T_world_workcell @ cam.board.T_workcell_board
    pts = board.corners_board() @ T_cb[:3, :3].T + T_cb[:3, 3]
    return frame, cam.intrinsics.project(pts), T_cb


@pytest.mark.parametrize("dist", [(0, 0, 0, 0, 0), DIST], ids=["pinhole", "distorted"])
@pytest.mark.parametrize(
    "blur, noise", [(0.0, 0.0), (1.2, 6.0)], ids=["sensor", "extra blur+noise"]
)
def test_corners_and_pose_match_the_truth(board, dist, blur, noise):
    frame, truth_px, T_cb = render(board, [0.12, 0.45, 0.2], dist)
    image = frame.color.astype(np.float32)
    if blur:
        image = cv2.GaussianBlur(image, (0, 0), blur)
    if noise:
        image += np.random.default_rng(0).normal(0, noise, image.shape)
    image = np.clip(image, 0, 255).astype(np.uint8)
    det = detect_board(image, board, "rendered")
    assert det.usable and len(det.ids) >= board.corner_count - 6  # a marker may go under noise
    err = det.corners - truth_px[det.ids]
    assert np.sqrt(np.mean(np.sum(err**2, axis=1))) < 0.3  # pixels
    T, rms = board_pose(det, board, frame.intrinsics)
    assert rms < 0.4
    assert np.linalg.norm(T[:3, 3] - T_cb[:3, 3]) < 1.5e-3  # at ~0.48 m
    assert rotation_angle(T, T_cb) < np.deg2rad(0.2)


def test_partial_board_still_gives_corners(board):
    frame, truth_px, _ = render(board, [0.25, 0.6, 0.2], target=[0.25, 0.6, -0.25])  # half out
    det = detect_board(frame.color, board)
    assert 6 <= len(det.ids) < board.corner_count
    err = det.corners - truth_px[det.ids]
    assert np.abs(err).max() < 0.6


def test_no_board_and_too_few_corners(board):
    empty = np.full((480, 640, 3), 128, np.uint8)
    det = detect_board(empty, board, "grey.png")
    assert not det.usable and det.why == "no board markers found"
    with pytest.raises(CalibrationError, match="grey.png: no board pose: no board markers found"):
        board_pose(det, board, None)


def test_a_board_file_that_does_not_match_is_named(board):
    frame, _, _ = render(board, [0.05, 0.5, 0.2])
    other_dict = BoardSpec(9, 6, 0.028, 0.021, "DICT_5X5_100")
    assert diagnose([frame.color], other_dict).startswith(
        "the images show"
    ) and "DICT_4X4_50" in diagnose([frame.color], other_dict)
    with pytest.raises(CalibrationError) as e:
        detect_all([("a.png", frame.color), ("b.png", frame.color)], other_dict)
    msg = str(e.value)
    assert "the board file does not match the images" in msg and "DICT_4X4_50" in msg
    assert "\n" not in msg
    # a board printed in the legacy pattern (even squares_y) read without the flag
    legacy = BoardSpec(9, 6, 0.028, 0.021, "DICT_4X4_50", legacy=True)
    frame_legacy, _, _ = render(legacy, [0.05, 0.5, 0.2])
    assert detect_board(frame_legacy.color, board).why.endswith(
        "(legacy pattern or board size differs)"
    )
    assert '"legacy": true' in diagnose([frame_legacy.color], board)
