"""Plain data that crosses the hardware boundary: intrinsics, RGB-D frames, workcells.

Images in memory: color uint8 (H, W, 3) RGB; depth float32 (H, W) meters, 0 = no return,
registered to the color camera.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from robot_io.errors import RobotIOError
from robot_io.poses import make_pose

NO_DISTORTION = (0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Intrinsics:
    """Intrinsics of the color camera (pixels), OpenCV convention: pinhole K and the
    Brown-Conrady distortion (k1, k2, p1, p2, k3) of cv2.projectPoints / undistortPoints.

    `dist` is all zeros for an ideal (or already rectified) camera; then `rays()` and
    `project()` are the plain pinhole formulas. Scaled or cropped images keep `dist`: the
    coefficients act on normalized coordinates, which scaling and cropping do not change.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = NO_DISTORTION

    def __post_init__(self) -> None:
        d = tuple(float(v) for v in self.dist)
        if len(d) != 5 or not all(np.isfinite(d)):
            raise RobotIOError(
                f"expected 5 finite distortion coefficients k1 k2 p1 p2 k3, got {self.dist!r}"
            )
        object.__setattr__(self, "dist", d)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        """(5,) float64 distortion coefficients k1 k2 p1 p2 k3."""
        return np.array(self.dist, np.float64)

    @property
    def distorted(self) -> bool:
        return any(v != 0.0 for v in self.dist)

    @property
    def pinhole(self) -> Intrinsics:
        """The same camera without distortion (what an undistorted image follows)."""
        return dataclasses.replace(self, dist=NO_DISTORTION)

    def scaled(self, s: int) -> Intrinsics:
        """Intrinsics of the image subsampled by s (pixel (u, v) = full-resolution (s u, s v))."""
        return dataclasses.replace(
            self, width=-(-self.width // s), height=-(-self.height // s),
            fx=self.fx / s, fy=self.fy / s, cx=self.cx / s, cy=self.cy / s,
        )  # fmt: skip

    def cropped(self, x0: int, y0: int, x1: int, y1: int) -> Intrinsics:
        """Intrinsics of the crop [y0:y1, x0:x1]."""
        return dataclasses.replace(
            self, width=x1 - x0, height=y1 - y0, cx=self.cx - x0, cy=self.cy - y0
        )

    @classmethod
    def from_K(cls, K: np.ndarray | list, width: int, height: int, dist: Any = None) -> Intrinsics:
        K = np.asarray(K, dtype=np.float64)
        d = NO_DISTORTION if dist is None else _dist5(dist)
        return cls(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), d)

    @classmethod
    def f200_like(cls) -> Intrinsics:
        """A RealSense F200-like color camera at 640x480 (the APC 2016 sensor)."""
        return cls(640, 480, 615.0, 615.0, 319.5, 239.5)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["dist"] = list(self.dist)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Intrinsics:
        return cls(
            int(d["width"]),
            int(d["height"]),
            *(float(d[k]) for k in ("fx", "fy", "cx", "cy")),
            _dist5(d.get("dist")) if d.get("dist") is not None else NO_DISTORTION,
        )

    def normalized(self) -> np.ndarray:
        """(H, W, 2) float64 normalized coordinates (x/z, y/z) of every pixel center's ray,
        distortion removed (cv2.undistortPoints) when the camera has any."""
        u, v = np.meshgrid(
            np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64)
        )
        if not self.distorted:
            return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy], axis=-1)
        uv = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
        xy = cv2.undistortPoints(
            uv, self.K, self.D, None, None, None,
            (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10),
        )  # fmt: skip
        return xy.reshape(self.height, self.width, 2)

    def rays(self) -> np.ndarray:
        """(H, W, 3) camera-frame directions with z = 1 for every pixel center."""
        xy = self.normalized()
        return np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], axis=-1)

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) float64 pixel coordinates of (N, 3) camera-frame points (z > 0), with the
        distortion applied."""
        if not self.distorted:
            # f x / z + c in float64, one column at a time and in place (float32 points are
            # widened as each column is read, not copied whole first)
            p = np.asarray(points).reshape(-1, 3)
            z = p[:, 2].astype(np.float64)
            uv = np.empty((len(p), 2))
            for i, (f, c) in enumerate(((self.fx, self.cx), (self.fy, self.cy))):
                q = np.multiply(p[:, i], f, dtype=np.float64)
                q /= z
                q += c
                uv[:, i] = q
            return uv
        p = np.asarray(points, np.float64).reshape(-1, 3)
        uv, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.D)
        return uv.reshape(-1, 2)


def _dist5(dist: Any) -> tuple[float, float, float, float, float]:
    """k1 k2 p1 p2 k3 from 4, 5 or more coefficients (OpenCV's order; extra terms must be 0)."""
    d = [float(v) for v in np.asarray(dist, np.float64).ravel()]
    if len(d) == 4:
        d.append(0.0)
    if len(d) < 5 or any(v != 0.0 for v in d[5:]):
        raise RobotIOError(
            f"expected distortion k1 k2 p1 p2 [k3] (OpenCV order), got {len(d)} values {d}"
        )
    return tuple(d[:5])  # type: ignore[return-value]


@dataclass
class RGBDFrame:
    """One registered RGB-D capture.

    color: (H, W, 3) uint8 RGB. depth: (H, W) float32 meters, 0 = no return.
    T_world_camera: (4, 4) camera-to-world pose, or None when the camera alone took it
    (the collector fills it from the arm's reported pose and the hand-eye calibration).
    timestamp: seconds, of the color image, on the camera's clock (the host's for the
    simulator); depth_timestamp: of the depth image on the same clock, or None when the
    camera delivers the two as one frameset without separate stamps.
    ground_truth: simulator only, e.g. {"mask": (H, W) uint8, 0 = background, k = k-th
    object of the round}; never read by the labeler.
    """

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    T_world_camera: np.ndarray | None = None
    timestamp: float = 0.0
    device: dict[str, str] = field(default_factory=dict)
    ground_truth: dict[str, np.ndarray] | None = None
    depth_timestamp: float | None = None

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.color.shape != (h, w, 3) or self.color.dtype != np.uint8:
            raise RobotIOError(
                f"expected color uint8 ({h}, {w}, 3), got {self.color.dtype} {self.color.shape}"
            )
        if self.depth.shape != (h, w) or self.depth.dtype != np.float32:
            raise RobotIOError(
                f"expected depth float32 ({h}, {w}) in meters, got {self.depth.dtype} {self.depth.shape}"
            )

    def points_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) camera-frame points of the valid depth pixels, and their (N,) flat indices."""
        idx = np.flatnonzero(self.depth > 0)
        z = self.depth.ravel()[idx].astype(np.float64)
        v, u = np.divmod(idx, self.intrinsics.width)
        K = self.intrinsics
        pts = np.column_stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z])
        return pts, idx


WORKCELL_KINDS = ("shelf_bin", "tote")


@dataclass(frozen=True)
class WorkcellSpec:
    """A shelf bin or a tote, as an axis-aligned interior box placed in the world.

    Workcell frame: origin at the center of the interior floor, x across the width (to the
    right seen from the robot), y away from the robot, z up. A shelf bin opens toward the
    robot (the y = -depth/2 face); a tote opens upward (the z = height face).
    size: interior (width, depth, height) in meters.
    """

    kind: str
    id: str
    size: tuple[float, float, float]
    T_world_workcell: np.ndarray = field(compare=False)

    def __post_init__(self) -> None:
        if self.kind not in WORKCELL_KINDS:
            raise RobotIOError(f"expected workcell kind in {WORKCELL_KINDS}, got {self.kind!r}")

    @classmethod
    def shelf_bin(cls, id: str = "bin_B") -> WorkcellSpec:
        """An APC-style shelf bin: 0.27 m wide, 0.43 m deep, 0.22 m high, front open."""
        return cls("shelf_bin", id, (0.27, 0.43, 0.22), make_pose(t=[0.0, 1.00, 0.30]))

    @classmethod
    def tote(cls, id: str = "tote") -> WorkcellSpec:
        """An APC-style tote: 0.60 x 0.40 x 0.20 m, top open, on a table below the base."""
        return cls("tote", id, (0.60, 0.40, 0.20), make_pose(t=[0.0, 0.50, -0.25]))

    @classmethod
    def default(cls, kind: str) -> WorkcellSpec:
        if kind == "shelf_bin":
            return cls.shelf_bin()
        if kind == "tote":
            return cls.tote()
        raise RobotIOError(f"expected workcell kind in {WORKCELL_KINDS}, got {kind!r}")

    @property
    def opening_center_workcell(self) -> np.ndarray:
        """(3,) center of the open face, in workcell coordinates."""
        w, d, h = self.size
        return np.array([0.0, -d / 2, h / 2]) if self.kind == "shelf_bin" else np.array([0, 0, h])

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "id": self.id,
            "size": list(self.size),
            "T_world_workcell": np.asarray(self.T_world_workcell).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WorkcellSpec:
        return cls(
            d["kind"], d["id"], tuple(float(s) for s in d["size"]), np.array(d["T_world_workcell"])
        )
