"""Hand-eye calibration: where the camera sits on the flange (T_tool_camera).

`default_T_tool_camera()` is the simulator's mount and the starting guess for a real one;
`calibrate_hand_eye` solves the eye-in-hand problem AX = XB with cv2.calibrateHandEye from
pairs (T_world_tool as the arm reports it, T_camera_target from a detected board);
`solve_hand_eye` runs every method and picks the one whose calibration, made without a
station, best predicts where that station saw the board (held-out consistency).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from robot_io.poses import invert, make_pose, rotation_angle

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


MIN_AXIS_SPREAD = 0.15


def rotation_axis_spread(T_world_tool_list: Sequence[np.ndarray]) -> tuple[float, np.ndarray]:
    """Whether the motions between stations rotate about more than one axis: the second
    singular value over the first (0 = one axis, ~0.7 = well spread) of the unit rotation
    axes (tool frame) of the motions from station 0 to every station rotating by more than
    2 degrees, and the main axis (3,)."""
    axes = []
    T0 = np.asarray(T_world_tool_list[0])
    for T in T_world_tool_list[1:]:
        rv = Rotation.from_matrix(T0[:3, :3].T @ np.asarray(T)[:3, :3]).as_rotvec()
        if np.linalg.norm(rv) > np.deg2rad(2.0):
            axes.append(rv / np.linalg.norm(rv))
    if len(axes) < 2:
        return 0.0, (axes[0] if axes else np.array([0.0, 0.0, 1.0]))
    _, sv, vt = np.linalg.svd(np.array(axes))
    return float(sv[1] / sv[0]), vt[0]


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
    two_axes, axis = rotation_axis_spread(tools)
    if two_axes < MIN_AXIS_SPREAD:
        raise CalibrationError(
            f"all station rotations are about one axis ({np.round(axis, 2).tolist()} in the "
            "tool frame): the camera's position along that axis is then unknown; add stations "
            "that rotate about a second axis"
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


def _mean_pose(poses: Sequence[np.ndarray]) -> np.ndarray:
    """(4, 4) chordal mean of rigid poses (mean rotation, mean translation)."""
    R = Rotation.from_matrix(np.array([T[:3, :3] for T in poses])).mean().as_matrix()
    return make_pose(R, np.mean([T[:3, 3] for T in poses], axis=0))


def _point_error(T_a: np.ndarray, T_b: np.ndarray, points: np.ndarray) -> float:
    """Mean distance (m) between (N, 3) target points placed by two poses."""
    pa = points @ T_a[:3, :3].T + T_a[:3, 3]
    pb = points @ T_b[:3, :3].T + T_b[:3, 3]
    return float(np.mean(np.linalg.norm(pa - pb, axis=1)))


@dataclass
class HandEyeResult:
    """The chosen (4, 4) T_tool_camera and how every method did.

    methods: name -> {"T_tool_camera", "held_out_mm"}: the mean displacement of the target
    points between where a station saw the board and where a calibration made without that
    station (and the board pose it implies) puts it, over all stations. stations: per
    station residuals of the chosen calibration: {"id", "t_mm", "r_deg"} of the board pose
    this station implies in the world against the mean of all stations. T_world_target: the
    board's pose in the world by the chosen calibration.
    """

    T_tool_camera: np.ndarray
    method: str
    methods: dict[str, dict[str, Any]]
    stations: list[dict[str, Any]]
    T_world_target: np.ndarray
    warnings: list[str] = field(default_factory=list)

    @property
    def max_residual(self) -> tuple[float, float]:
        """(mm, deg) largest per-station residual."""
        return (
            max(s["t_mm"] for s in self.stations),
            max(s["r_deg"] for s in self.stations),
        )


def solve_hand_eye(
    T_world_tool_list: Sequence[np.ndarray],
    T_camera_target_list: Sequence[np.ndarray],
    ids: Sequence[int] | None = None,
    target_points: np.ndarray | None = None,
    methods: Sequence[str] = tuple(HAND_EYE_METHODS),
) -> HandEyeResult:
    """Every cv2.calibrateHandEye method on N >= 3 pose pairs (see calibrate_hand_eye), the
    one with the smallest held-out displacement chosen. target_points: (M, 3) points in the
    target frame that the displacement is measured at (default: its origin), e.g. the board's
    corners."""
    tools = [np.asarray(T, np.float64) for T in T_world_tool_list]
    targets = [np.asarray(T, np.float64) for T in T_camera_target_list]
    ids = list(range(len(tools))) if ids is None else list(ids)
    pts = np.zeros((1, 3)) if target_points is None else np.asarray(target_points, np.float64)
    n = len(tools)
    results: dict[str, dict[str, Any]] = {}
    for m in methods:
        X = calibrate_hand_eye(tools, targets, method=m)
        errs = []
        if n >= 4:
            for k in range(n):
                rest = [i for i in range(n) if i != k]
                try:
                    Xk = calibrate_hand_eye(
                        [tools[i] for i in rest], [targets[i] for i in rest], method=m
                    )
                except CalibrationError:
                    errs.append(np.inf)  # the others alone do not constrain it
                    continue
                board = _mean_pose([tools[i] @ Xk @ targets[i] for i in rest])
                predicted = invert(tools[k] @ Xk) @ board
                errs.append(_point_error(predicted, targets[k], pts))
        results[m] = {
            "T_tool_camera": X,
            "held_out_mm": float(np.mean(errs)) * 1000 if errs else float("nan"),
        }
    order = sorted(results, key=lambda m: (not np.isfinite(results[m]["held_out_mm"]),
                                           results[m]["held_out_mm"]))  # fmt: skip
    best = order[0]
    X = results[best]["T_tool_camera"]
    implied = [tools[i] @ X @ targets[i] for i in range(n)]
    board = _mean_pose(implied)
    center = pts.mean(axis=0)
    c_ref = board[:3, :3] @ center + board[:3, 3]
    stations = [
        {
            "id": int(ids[i]),
            "t_mm": float(np.linalg.norm(T[:3, :3] @ center + T[:3, 3] - c_ref)) * 1000,
            "r_deg": float(np.rad2deg(rotation_angle(board, T))),
        }
        for i, T in enumerate(implied)
    ]
    return HandEyeResult(X, best, results, stations, board)
