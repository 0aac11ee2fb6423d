"""The hand-eye file: where the camera sits on the flange, how it was found, how well.

    {"schema": "robolabel.hand_eye/1", "kind": "eye_in_hand",
     "T_tool_camera": 4x4 (m), "method": "tsai",
     "methods": {"tsai": {"T_tool_camera": 4x4, "held_out_mm": 0.1}, ...},
     "stations": [{"id": 0, "t_mm": 0.1, "r_deg": 0.02, "corners": 40, "reprojection_px": 0.1}, ...],
     "T_world_board": 4x4, "board": {...}, "intrinsics": {...}, "stations_dir": "...",
     "max_residual_mm": .., "max_residual_deg": .., "created": ..}

`collect --hand-eye FILE` reads T_tool_camera from it (checked to be a rigid transform).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from calibration.errors import CalibrationError
from calibration.files import read_json, rigid_pose, write_json
from calibration.hand_eye import HandEyeResult

SCHEMA = "robolabel.hand_eye/1"


def hand_eye_record(result: HandEyeResult, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    t_mm, r_deg = result.max_residual
    return {
        "schema": SCHEMA,
        "kind": "eye_in_hand",
        "T_tool_camera": result.T_tool_camera.tolist(),
        "method": result.method,
        "methods": {
            m: {"T_tool_camera": v["T_tool_camera"].tolist(), "held_out_mm": v["held_out_mm"]}
            for m, v in result.methods.items()
        },
        "stations": result.stations,
        "max_residual_mm": t_mm,
        "max_residual_deg": r_deg,
        "T_world_board": result.T_world_target.tolist(),
        "warnings": result.warnings,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **(extra or {}),
    }


def write_hand_eye_file(
    path: Path, result: HandEyeResult, extra: dict[str, Any] | None = None
) -> None:
    write_json(Path(path), hand_eye_record(result, extra))


def read_hand_eye_file(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """(4, 4) T_tool_camera of a hand-eye file, and the whole record."""
    path = Path(path)
    d = read_json(path, SCHEMA, "hand-eye file (robolabel calibrate hand-eye)")
    if "T_tool_camera" not in d:
        raise CalibrationError(f"{path}: hand-eye file has no T_tool_camera")
    return rigid_pose(d["T_tool_camera"], f"T_tool_camera in {path}"), d
