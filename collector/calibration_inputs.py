"""The calibration files a collection uses: hand-eye, camera (intrinsics), workcell pose.

    cal = calibration_inputs(cfg)            # reads and checks the files, refuses hardware
    workcell = cal.place(workcell)           #   without a hand-eye file
    cal.apply(meta, camera)                  # session.json: camera K, dist; "calibration"

Without a hand-eye file the simulator's mount (calibration.hand_eye.default_T_tool_camera)
is used, and only with `--robot sim`. session.json "calibration" records every file used
(absolute path and sha256) or where the value came from instead.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibration.errors import CalibrationError
from calibration.files import sha256_file
from calibration.hand_eye import default_T_tool_camera
from calibration.hand_eye_file import read_hand_eye_file
from calibration.intrinsics import read_camera_file
from calibration.workcell import read_workcell_pose_file
from collector.config import CollectConfig
from robot_io.devices import Camera
from robot_io.types import Intrinsics, WorkcellSpec


def _file_record(path: str) -> dict[str, Any]:
    p = Path(path).resolve()
    return {"file": str(p), "sha256": sha256_file(p)}


@dataclass
class CalibrationInputs:
    T_tool_camera: np.ndarray
    intrinsics: Intrinsics | None = None  # from the camera file; None: the camera's own
    T_world_workcell: np.ndarray | None = None  # from the workcell pose file
    record: dict[str, Any] = field(default_factory=dict)

    def place(self, workcell: WorkcellSpec) -> WorkcellSpec:
        """The workcell at the pose of the workcell pose file (unchanged without one)."""
        if self.T_world_workcell is None:
            return workcell
        return dataclasses.replace(workcell, T_world_workcell=self.T_world_workcell)

    def apply(self, meta: dict[str, Any], camera: Camera) -> None:
        """Put the camera file's intrinsics (checked against the camera's image size) and
        the calibration record into the session metadata."""
        if self.intrinsics is not None:
            K, own = self.intrinsics, camera.intrinsics
            if (K.width, K.height) != (own.width, own.height):
                raise CalibrationError(
                    f"expected the camera file {self.record['intrinsics']['file']} for "
                    f"{own.width}x{own.height} images (what the camera streams), got "
                    f"{K.width}x{K.height}; calibrate this camera mode"
                )
            meta["camera"].update(K=K.K.tolist(), dist=list(K.dist))
        meta["calibration"] = self.record


def calibration_inputs(cfg: CollectConfig) -> CalibrationInputs:
    """Read the files named by cfg.hand_eye / cfg.intrinsics / cfg.workcell_pose."""
    record: dict[str, Any] = {}
    if cfg.hand_eye:
        T, d = read_hand_eye_file(Path(cfg.hand_eye))
        record["hand_eye"] = {**_file_record(cfg.hand_eye), "method": d.get("method")}
    elif cfg.robot == "sim":
        T = default_T_tool_camera()
        record["hand_eye"] = {"file": None, "source": "the simulator's camera mount (--robot sim)"}
    else:
        raise CalibrationError(
            f"collecting with --robot {cfg.robot} needs the camera's mount: make a hand-eye "
            "file with `robolabel calibrate hand-eye --robot ur --robot-host HOST --camera "
            "CAMERA --board board.json --out hand_eye.json`, then pass --hand-eye hand_eye.json"
        )
    cal = CalibrationInputs(np.asarray(T, np.float64), record=record)
    if cfg.intrinsics:
        cal.intrinsics, d = read_camera_file(Path(cfg.intrinsics))
        record["intrinsics"] = {**_file_record(cfg.intrinsics), "rms_px": d.get("rms_px")}
    else:
        record["intrinsics"] = {"file": None, "source": "the camera's own intrinsics"}
    if cfg.workcell_pose:
        cal.T_world_workcell, d = read_workcell_pose_file(Path(cfg.workcell_pose))
        if d.get("kind") not in (None, cfg.workcell):
            raise CalibrationError(
                f"{cfg.workcell_pose}: expected the pose of a {cfg.workcell} workcell, got a "
                f"{d.get('kind')}; pass --workcell {d.get('kind')} or the right file"
            )
        record["workcell_pose"] = _file_record(cfg.workcell_pose)
    else:
        record["workcell_pose"] = {"file": None, "source": f"the default {cfg.workcell} pose"}
    return cal
