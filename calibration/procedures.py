"""The calibration steps end to end, as `robolabel calibrate ...` and the benchmark run them.

    run = run_stations(arm, camera, spec, folder, T_tool_camera_guess, K)   # plan or resume
    result = intrinsics_from_images(images_of_run(run), spec)               # camera file
    he = hand_eye_from_run(run, K)                                          # hand-eye file

Every step refuses bad input with one line naming the images or stations concerned, before
anything is written.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.board import BoardSpec
from calibration.detection import Detection, board_pose, detect_board, diagnose
from calibration.errors import CalibrationError
from calibration.hand_eye import HandEyeResult, solve_hand_eye
from calibration.intrinsics import IntrinsicsResult, calibrate_intrinsics, check_detections
from calibration.stations import (
    StationRun,
    check_stations,
    locate_board,
    make_stations,
    plan_meta,
    wait_settled,
)
from robot_io.devices import Arm, Camera
from robot_io.types import Intrinsics

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def run_stations(
    arm: Arm,
    camera: Camera,
    spec: BoardSpec,
    folder: Path,
    T_tool_camera_guess: np.ndarray,
    K: Intrinsics,
    start_pose: np.ndarray | None = None,
    settle: Callable[[Arm], np.ndarray] = wait_settled,
    discard_frames: int = 0,
    devices: dict[str, Any] | None = None,
    on_station: Callable[[int, int, Any], None] | None = None,
) -> StationRun:
    """Capture the calibration stations into `folder`: a new plan around the board the
    camera sees from the arm's pose (after moving to `start_pose`, a (4, 4) T_world_tool,
    when given), or, when `folder` holds a station run, its missing stations."""
    folder = Path(folder)
    if StationRun.is_run(folder):
        run = StationRun.open(folder, repair=True)
        if run.board != spec:
            raise CalibrationError(
                f"{folder} was planned with the board {run.board.describe()}, the board file "
                f"given is {spec.describe()}; give the same board file or a new folder"
            )
    else:
        if start_pose is not None:
            arm.check_reachable(start_pose, "the start pose")
            arm.move_to(start_pose)
            settle(arm)
        T_world_board = locate_board(arm, camera, spec, T_tool_camera_guess, K)
        stations = make_stations(T_world_board, spec, K, T_tool_camera_guess)
        keep, dropped = check_stations(stations, arm)  # before anything moves
        meta = plan_meta(
            T_world_board, T_tool_camera_guess, K, camera.info(), devices or {}, dropped
        )
        run = StationRun.create(folder, spec, keep, meta)
    run.capture(arm, camera, settle=settle, discard_frames=discard_frames, on_station=on_station)
    return run


def images_of_run(run: StationRun) -> list[tuple[str, np.ndarray]]:
    """(name, RGB image) of every journaled station."""
    return [(f"station {c.id} ({c.files['color']})", run.image(c)) for c in run.journaled()]


def read_image_folder(folder: Path) -> list[tuple[str, np.ndarray]]:
    """(path, RGB image) of a folder's board images: a station run's, or every image file
    in the folder (or its color/ subfolder), skipping depth images."""
    folder = Path(folder)
    if StationRun.is_run(folder):
        return images_of_run(StationRun.open(folder))
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: no such folder of board images")
    base = folder / "color" if (folder / "color").is_dir() else folder
    paths = sorted(
        p for p in base.iterdir()
        if p.suffix.lower() in IMAGE_SUFFIXES and "depth" not in p.name.lower()
    )  # fmt: skip
    if not paths:
        raise CalibrationError(
            f"{folder}: expected board images ({', '.join(IMAGE_SUFFIXES)}), found none"
        )
    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise CalibrationError(f"{p}: not a readable image")
        out.append((str(p), cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))
    return out


def detect_all(images: list[tuple[str, np.ndarray]], spec: BoardSpec) -> list[Detection]:
    """Detections of every image; when the board is found in none, raise saying why the
    board file does not match (dictionary, legacy pattern) if that can be told."""
    dets = [detect_board(img, spec, name) for name, img in images]
    if images and not any(d.usable for d in dets):
        why = diagnose([img for _, img in images], spec)
        raise CalibrationError(
            f"the board file does not match the images: no usable {spec.describe()} board in "
            f"any of {len(images)} images ({dets[0].name}: {dets[0].why})"
            + (f"; {why}" if why else "; check the board file and that the board is in view")
        )
    return dets


def intrinsics_from_images(
    images: list[tuple[str, np.ndarray]], spec: BoardSpec, skip_unusable: bool = False
) -> IntrinsicsResult:
    return calibrate_intrinsics(detect_all(images, spec), spec, skip_unusable)


def hand_eye_from_run(run: StationRun, K: Intrinsics, skip_unusable: bool = False) -> HandEyeResult:
    """Solve the hand-eye calibration of a station run (board poses with intrinsics K)."""
    spec = run.board
    captures = run.journaled()
    images = images_of_run(run)
    if len(captures) < 3:
        raise CalibrationError(
            f"{run.path}: fewer than 3 usable stations: {len(captures)} captured; capture "
            "more (run the same command without --from to continue)"
        )
    dets = detect_all(images, spec)
    size = dets[0].size
    if size != (K.width, K.height):
        raise CalibrationError(
            f"the intrinsics are for {K.width}x{K.height} images, the stations of {run.path} are "
            f"{size[0]}x{size[1]}; give the camera file of this camera"
        )
    good = check_detections(dets, skip_unusable)
    if len(good) < 3:
        raise CalibrationError(
            f"{run.path}: fewer than 3 usable stations: the board is usable in {len(good)} of "
            f"{len(dets)} ("
            + "; ".join(f"{d.name}: {d.why}" for d in dets if not d.usable)[:400]
            + ")"
        )
    tools, targets, ids, info = [], [], [], {}
    for c, d in zip(captures, dets, strict=True):
        if not d.usable:
            continue
        T, rms = board_pose(d, spec, K)
        tools.append(c.T_world_tool)
        targets.append(T)
        ids.append(c.id)
        info[c.id] = {"corners": int(len(d.ids)), "reprojection_px": rms}
    try:
        result = solve_hand_eye(tools, targets, ids, spec.corners_board())
    except CalibrationError as e:
        raise CalibrationError(f"{run.path}: {e}") from None
    for s in result.stations:
        s.update(info[s["id"]])
    return result
