"""Calibration stations: camera poses around a fixed board, checked before any motion, and
their capture as a resumable run (journal), so every solve can be redone offline.

    T_world_board = locate_board(arm, camera, spec, T_tool_camera_guess)   # from where the arm is
    stations = make_stations(T_world_board, spec, camera.intrinsics, T_tool_camera_guess)
    keep, dropped = check_stations(stations, arm)     # box + IK for every station, nothing moves
    run = StationRun.create(folder, spec, keep, ...); run.capture(arm, camera)
    run = StationRun.open(folder)                      # resume, or solve again (`--from FOLDER`)

A station folder:

    stations.json   schema, board, the plan (every station's target T_world_tool and
                    T_world_camera), the hand-eye guess and board pose the plan was made from,
                    the camera's intrinsics and info, the devices
    journal.jsonl   one line per finished capture: station id, files, sha256, T_world_tool as
                    the arm reported it after settling, time; the journal is the truth
    station-00/color.png ...

Stations (deterministic): the camera on spheres of 0.38-0.55 m around the board's center,
tilted up to 35 degrees from the board's normal in eight directions (rotations about two
axes in the board plane), rolled about its optical axis by up to 30 degrees (the third
axis), and with the board pushed toward each edge and corner of the image (so one run
also covers the image for the intrinsics).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from calibration.board import BoardSpec
from calibration.detection import board_pose, detect_board
from calibration.errors import CalibrationError
from calibration.files import atomic_write_bytes, read_json, write_json
from calibration.hand_eye import MIN_AXIS_SPREAD, rotation_axis_spread
from robot_io.devices import Arm, Camera
from robot_io.errors import RobotIOError
from robot_io.poses import invert, look_at, rotation_angle
from robot_io.types import Intrinsics

SCHEMA = "robolabel.stations/1"
MIN_STATIONS = 12

# (tilt deg from the board normal, azimuth deg in the board plane, roll deg about the optical
# axis, distance m, where the board's center appears: (u, v) as a share of the half image)
STATION_TABLE: tuple[tuple[float, float, float, float, tuple[float, float]], ...] = (
    (0, 0, 0, 0.45, (0.0, 0.0)),
    (20, 0, 15, 0.42, (0.0, 0.0)),
    (20, 90, -15, 0.42, (0.0, 0.0)),
    (20, 180, 15, 0.42, (0.0, 0.0)),
    (20, 270, -15, 0.42, (0.0, 0.0)),
    (35, 45, 0, 0.40, (0.0, 0.0)),
    (35, 135, 25, 0.40, (0.0, 0.0)),
    (35, 225, 0, 0.40, (0.0, 0.0)),
    (35, 315, -25, 0.40, (0.0, 0.0)),
    (12, 45, 30, 0.48, (0.6, 0.55)),
    (12, 135, -30, 0.48, (-0.6, 0.55)),
    (12, 225, 30, 0.48, (-0.6, -0.55)),
    (12, 315, -30, 0.48, (0.6, -0.55)),
    (25, 0, 0, 0.50, (0.65, 0.0)),
    (25, 90, 10, 0.50, (0.0, 0.6)),
    (25, 180, 0, 0.50, (-0.65, 0.0)),
    (25, 270, -10, 0.50, (0.0, -0.6)),
    (8, 0, 90, 0.55, (0.0, 0.0)),
    (30, 0, -20, 0.38, (0.3, -0.3)),
    (30, 180, 20, 0.38, (-0.3, 0.3)),
)  # fmt: skip


@dataclass
class Station:
    """One planned capture: id, target (4, 4) T_world_camera, and the T_world_tool that puts
    the camera there under the hand-eye guess."""

    id: int
    T_world_camera: np.ndarray
    T_world_tool: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "T_world_camera": self.T_world_camera.tolist(),
            "T_world_tool": self.T_world_tool.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Station:
        return cls(
            int(d["id"]),
            np.asarray(d["T_world_camera"], np.float64),
            np.asarray(d["T_world_tool"], np.float64),
        )


def _rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) smallest rotation that takes unit vector a to unit vector b."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


def make_stations(
    T_world_board: np.ndarray,
    spec: BoardSpec,
    K: Intrinsics,
    T_tool_camera: np.ndarray,
    scale: float = 1.0,
) -> list[Station]:
    """The STATION_TABLE around a board at (4, 4) T_world_board; `scale` multiplies every
    distance (a bigger board wants a larger one)."""
    w, h = spec.size_m
    T_wb = np.asarray(T_world_board, np.float64)
    center = T_wb[:3, :3] @ [w / 2, h / 2, 0.0] + T_wb[:3, 3]
    normal = -T_wb[:3, 2]  # toward the side the print faces
    bx, by = T_wb[:3, 0], T_wb[:3, 1]
    stations = []
    for i, (tilt, azim, roll, dist, (fu, fv)) in enumerate(STATION_TABLE):
        a = np.deg2rad(azim)
        axis = np.cos(a) * bx + np.sin(a) * by  # tilt about this in-plane axis
        view = Rotation.from_rotvec(np.deg2rad(tilt) * axis).apply(normal)
        eye = center + dist * scale * view
        T = look_at(eye, center, -by)  # image up = board -y: the print reads upright
        T[:3, :3] = T[:3, :3] @ Rotation.from_euler("z", roll, degrees=True).as_matrix()
        # turn the camera about its center so the board's center lands at (fu, fv)
        ray = np.array([fu * K.width / 2 / K.fx, fv * K.height / 2 / K.fy, 1.0])
        T[:3, :3] = T[:3, :3] @ _rotation_taking(ray / np.linalg.norm(ray), np.array([0, 0, 1.0]))
        stations.append(Station(i, T, T @ invert(np.asarray(T_tool_camera, np.float64))))
    return stations


def check_stations(stations: list[Station], arm: Arm) -> tuple[list[Station], list[str]]:
    """Stations the arm can reach inside its workspace box (checked, nothing moves), and one
    line per dropped station. Raises when fewer than MIN_STATIONS remain or their rotations
    are about one axis."""
    keep, dropped = [], []
    for s in stations:
        try:
            arm.check_reachable(s.T_world_tool, f"station {s.id}")
        except RobotIOError as e:
            dropped.append(str(e))
            continue
        keep.append(s)
    if len(keep) < MIN_STATIONS:
        raise CalibrationError(
            f"only {len(keep)} of {len(stations)} calibration stations are reachable (need "
            f"{MIN_STATIONS}); move the board nearer the middle of the workspace. "
            + "; ".join(dropped[:3])
        )
    spread, axis = rotation_axis_spread([s.T_world_tool for s in keep])
    if spread < MIN_AXIS_SPREAD:
        raise CalibrationError(
            f"the reachable stations rotate about one axis only ({np.round(axis, 2).tolist()} in "
            "the tool frame); hand-eye calibration needs rotations about two axes"
        )
    return keep, dropped


def wait_settled(
    arm: Arm,
    window_s: float = 0.25,
    tol_m: float = 5e-5,
    tol_rad: float = 1e-4,
    timeout_s: float = 10.0,
    poll_s: float = 0.02,
) -> np.ndarray:
    """Poll the arm's reported pose until it has stayed within tol for window_s; return it.
    Raises RobotIOError when it keeps moving for timeout_s."""
    start = time.monotonic()
    ref = arm.tool_pose()
    since = start
    while True:
        T = arm.tool_pose()
        now = time.monotonic()
        if np.linalg.norm(T[:3, 3] - ref[:3, 3]) > tol_m or rotation_angle(ref, T) > tol_rad:
            ref, since = T, now
        elif now - since >= window_s:
            return T
        if now - start > timeout_s:
            raise RobotIOError(
                f"the arm kept moving for {timeout_s:.0f} s after the motion (more than "
                f"{tol_m * 1000:.2f} mm within {window_s:.2f} s); nothing was captured"
            )
        time.sleep(poll_s)


def locate_board(
    arm: Arm, camera: Camera, spec: BoardSpec, T_tool_camera: np.ndarray, K: Intrinsics
) -> np.ndarray:
    """(4, 4) T_world_board seen from where the arm is now, through the hand-eye guess."""
    frame = camera.read()
    T_world_tool = arm.tool_pose()
    det = detect_board(frame.color, spec, "the start pose")
    if not det.usable:
        raise CalibrationError(
            f"the camera does not see the board from the arm's current pose ({det.why}); jog "
            "the arm so that the whole board is in view, then run again"
        )
    T_camera_board, _ = board_pose(det, spec, K)
    return T_world_tool @ np.asarray(T_tool_camera, np.float64) @ T_camera_board


@dataclass
class StationCapture:
    """A journaled station: its id, the image file (relative), sha256, reported pose."""

    id: int
    files: dict[str, str]
    sha256: dict[str, str]
    T_world_tool: np.ndarray
    time: float

    def to_json(self) -> dict[str, Any]:
        return {
            "station": self.id,
            "files": self.files,
            "sha256": self.sha256,
            "T_world_tool": self.T_world_tool.tolist(),
            "time": self.time,
        }


class StationRun:
    """A folder of calibration stations; see the module docstring."""

    def __init__(self, path: Path, meta: dict[str, Any], captures: dict[int, StationCapture]):
        self.path = Path(path)
        self.meta = meta
        self.captures = captures

    @property
    def board(self) -> BoardSpec:
        return BoardSpec.from_dict(self.meta["board"], str(self.path / "stations.json"))

    @property
    def stations(self) -> list[Station]:
        return [Station.from_dict(s) for s in self.meta["stations"]]

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_dict(self.meta["intrinsics"])

    @property
    def missing(self) -> list[Station]:
        return [s for s in self.stations if s.id not in self.captures]

    @classmethod
    def create(
        cls, path: Path, spec: BoardSpec, stations: list[Station], meta: dict[str, Any]
    ) -> StationRun:
        path = Path(path)
        if path.exists() and any(path.iterdir()):
            raise CalibrationError(
                f"{path} already exists and is not empty; choose a new folder, or give the "
                "same folder again only to resume a station run"
            )
        record = {
            "schema": SCHEMA,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "board": spec.to_dict(),
            **meta,
            "stations": [s.to_dict() for s in stations],
        }
        write_json(path / "stations.json", record)
        (path / "journal.jsonl").touch()
        return cls(path, record, {})

    @staticmethod
    def is_run(path: Path) -> bool:
        return (Path(path) / "stations.json").is_file()

    @classmethod
    def open(cls, path: Path, repair: bool = False) -> StationRun:
        """Open a station folder and replay its journal (`repair`: cut a torn last line)."""
        path = Path(path)
        meta = read_json(path / "stations.json", SCHEMA, "station run (stations.json)")
        journal = path / "journal.jsonl"
        if not journal.is_file():
            raise CalibrationError(f"{journal}: journal is missing")
        data = journal.read_bytes()
        lines = data.split(b"\n")
        captures: dict[int, StationCapture] = {}
        for n, raw in enumerate(lines[:-1], start=1):
            if not raw.strip():
                continue
            try:
                d = json.loads(raw)
                c = StationCapture(
                    int(d["station"]),
                    dict(d["files"]),
                    dict(d["sha256"]),
                    np.asarray(d["T_world_tool"], np.float64),
                    float(d["time"]),
                )
            except (ValueError, KeyError, TypeError) as e:
                raise CalibrationError(f"{journal} line {n}: not a station record ({e})") from None
            captures[c.id] = c
        if lines[-1] and repair:
            with open(journal, "r+b") as f:
                f.truncate(len(data) - len(lines[-1]))
        return cls(path, meta, captures)

    def image(self, capture: StationCapture) -> np.ndarray:
        """(H, W, 3) uint8 RGB of a journaled station, checked against its sha256."""
        p = self.path / capture.files["color"]
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise CalibrationError(f"{p}: station image is missing (journaled)") from None
        if hashlib.sha256(data).hexdigest() != capture.sha256.get("color"):
            raise CalibrationError(f"{p}: sha256 differs from journal.jsonl (changed or corrupt)")
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise CalibrationError(f"{p}: not a readable PNG")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def journaled(self) -> list[StationCapture]:
        return [self.captures[s.id] for s in self.stations if s.id in self.captures]

    def capture(
        self,
        arm: Arm,
        camera: Camera,
        settle: Callable[[Arm], np.ndarray] = wait_settled,
        discard_frames: int = 0,
        on_station: Callable[[int, int, Station], None] | None = None,
    ) -> None:
        """Move to every missing station, wait for the arm to settle, take a frame and
        journal it. A failure leaves every finished station journaled (resume with the same
        command)."""
        todo = self.missing
        for k, s in enumerate(todo, start=1):
            if on_station is not None:
                on_station(k, len(todo), s)
            try:
                arm.move_to(s.T_world_tool)
                settle(arm)
                for _ in range(discard_frames):
                    camera.read()
                frame = camera.read()
                T_world_tool = arm.tool_pose()
            except RobotIOError as e:
                raise RobotIOError(
                    f"station {s.id}: {e}. Stations so far are saved in {self.path}; run the "
                    "same command again to continue"
                ) from e
            ok, buf = cv2.imencode(
                ".png",
                cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_PNG_COMPRESSION, 1],
            )
            if not ok:
                raise CalibrationError(f"station {s.id}: could not encode the image as PNG")
            rel = f"station-{s.id:02d}/color.png"
            atomic_write_bytes(self.path / rel, buf.tobytes())
            c = StationCapture(
                s.id, {"color": rel}, {"color": hashlib.sha256(buf.tobytes()).hexdigest()},
                np.asarray(T_world_tool, np.float64), time.time(),
            )  # fmt: skip
            line = (json.dumps(c.to_json(), separators=(",", ":")) + "\n").encode()
            with open(self.path / "journal.jsonl", "ab") as f:
                f.write(line)
                f.flush()
                os.fsync(f.fileno())
            self.captures[s.id] = c


def plan_meta(
    T_world_board: np.ndarray,
    T_tool_camera: np.ndarray,
    K: Intrinsics,
    camera: dict[str, str],
    devices: dict[str, Any],
    dropped: list[str],
) -> dict[str, Any]:
    """The stations.json fields besides board and stations."""
    return {
        "T_world_board_guess": np.asarray(T_world_board).tolist(),
        "T_tool_camera_guess": np.asarray(T_tool_camera).tolist(),
        "intrinsics": K.to_dict(),
        "camera": camera,
        "devices": devices,
        "dropped": dropped,
    }
