"""Hand-eye calibration: where the camera sits on the flange (T_tool_camera).

`default_T_tool_camera()` is the simulator's mount and the starting guess for a real one;
`calibrate_hand_eye` solves the eye-in-hand problem AX = XB with cv2.calibrateHandEye from
pairs (T_world_tool as the arm reports it, T_camera_target from a detected board).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from calibration.errors import CalibrationError
from robot_io.poses import make_pose, rotation_angle

DEFAULT_CAMERA_OFFSET_M = 0.06

HAND_EYE_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}


def default_T_tool_camera(offset_m: float = DEFAULT_CAMERA_OFFSET_M) -> np.ndarray:
    """(4, 4) the sim's camera mount: optical center `offset_m` in front of the flange on tool
    z, looking along tool z (OpenCV camera, z forward), image x along tool x."""
    return make_pose(np.eye(3), [0.0, 0.0, offset_m])


def _check_pose(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
        raise CalibrationError(f"expected {what} to be a (4, 4) rigid pose, got {T.shape} {T!r}")
    return T


def calibrate_hand_eye(
    T_world_tool_list: Sequence[np.ndarray],
    T_camera_target_list: Sequence[np.ndarray],
    method: str = "park",
) -> np.ndarray:
    """(4, 4) T_tool_camera from N >= 3 pose pairs of an eye-in-hand camera.

    T_world_tool_list: N (4, 4) flange poses in the robot base frame, as the arm reports them.
    T_camera_target_list: N (4, 4) poses of a fixed target (board) in the camera frame.
    The motions between stations should rotate about at least two different axes.
    """
    if method not in HAND_EYE_METHODS:
        raise CalibrationError(
            f"unknown hand-eye method {method!r}; known: {', '.join(HAND_EYE_METHODS)}"
        )
    n = len(T_world_tool_list)
    if n != len(T_camera_target_list):
        raise CalibrationError(
            f"expected as many camera-target poses as tool poses, got {len(T_camera_target_list)} "
            f"and {n}"
        )
    if n < 3:
        raise CalibrationError(f"expected at least 3 pose pairs for hand-eye calibration, got {n}")
    tools = [_check_pose(T, f"T_world_tool[{i}]") for i, T in enumerate(T_world_tool_list)]
    targets = [_check_pose(T, f"T_camera_target[{i}]") for i, T in enumerate(T_camera_target_list)]
    spread = max(rotation_angle(tools[0], T) for T in tools[1:])
    if spread < np.deg2rad(2.0):
        raise CalibrationError(
            f"expected tool rotations differing by >= 2 deg between stations, got at most "
            f"{np.rad2deg(spread):.2f} deg; add stations that tilt the camera"
        )
    R, t = cv2.calibrateHandEye(
        [T[:3, :3] for T in tools],
        [T[:3, 3].reshape(3, 1) for T in tools],
        [T[:3, :3] for T in targets],
        [T[:3, 3].reshape(3, 1) for T in targets],
        method=HAND_EYE_METHODS[method],
    )
    T_tool_camera = make_pose(np.asarray(R, dtype=np.float64), np.asarray(t).reshape(3))
    if not np.all(np.isfinite(T_tool_camera)):
        raise CalibrationError(f"hand-eye calibration ({method}) returned a non-finite pose")
    return T_tool_camera


def hand_eye_residuals(
    T_world_tool_list: Sequence[np.ndarray],
    T_camera_target_list: Sequence[np.ndarray],
    T_tool_camera: np.ndarray,
) -> tuple[float, float]:
    """(max translation m, max rotation rad) spread of the implied T_world_target over stations;
    a good calibration keeps the fixed target in one place."""
    T_world_target = [
        np.asarray(Tw) @ T_tool_camera @ np.asarray(Tc)
        for Tw, Tc in zip(T_world_tool_list, T_camera_target_list, strict=True)
    ]
    ref = T_world_target[0]
    dt = max(float(np.linalg.norm(T[:3, 3] - ref[:3, 3])) for T in T_world_target)
    dr = max(rotation_angle(ref, T) for T in T_world_target)
    return dt, dr
