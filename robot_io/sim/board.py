"""A printed ChArUco board in the simulated workcell: a textured plane composited into a render.

The board is the one a board.json describes (the keys of calibration.board.BoardSpec:
squares_x, squares_y, square_m, marker_m, dictionary, legacy), printed on a plate and laid
in the workcell at `T_workcell_board` (it moves with the workcell). Board frame as OpenCV's:
origin at the outer corner of the first square, x along squares_x, y along squares_y, z
into the board (away from a camera that sees the print).

`composite(render, world, T_world_camera, K)` intersects every pixel's ray with the board
plane after the world's own ray cast: where the board is in front of what the world found,
the pixel takes the board's depth (z), instance 0 (the board is background) and its shaded
print; pixels where something is nearer keep it (occlusion). Color is the mean of 3 x 3
sub-pixel rays, so the board's edges land at sub-pixel positions the way a real lens
integrates them (corner detection is then as accurate as on a real image); depth is the
pixel center's. The print is lit by the world's light like every other matte surface.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from robot_io.errors import RobotIOError
from robot_io.poses import invert, make_pose
from robot_io.sim.objects import MATERIAL_IDS
from robot_io.types import Intrinsics, WorkcellSpec

BOARD_KEYS = ("squares_x", "squares_y", "square_m", "marker_m", "dictionary", "legacy")
PLATE_M = 0.003  # the print is glued on a plate this thick: its face is this far off the floor
INK, PAPER, PLATE_BACK = 20.0, 232.0, 170.0  # 8-bit reflectances
TEXELS_PER_SQUARE = 256
SUPERSAMPLE = 3


@cache
def _texture(squares_x: int, squares_y: int, ratio: float, dictionary: str, legacy: bool):
    """(H, W) float32 reflectance image of the print, TEXELS_PER_SQUARE per square."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    board = cv2.aruco.CharucoBoard((squares_x, squares_y), 1.0, ratio, d)
    board.setLegacyPattern(legacy)
    n = TEXELS_PER_SQUARE
    img = board.generateImage((squares_x * n, squares_y * n), marginSize=0, borderBits=1)
    return (INK + (PAPER - INK) * (img.astype(np.float32) / 255.0)).astype(np.float32)


@cache
def _subpixel_normalized(K: Intrinsics, s: int) -> np.ndarray:
    """(H*s, W*s, 2) float32 normalized ray coordinates of the s x s sub-pixel centers of
    every pixel, distortion removed (only built for distorted cameras)."""
    fine = Intrinsics(
        K.width * s, K.height * s, K.fx * s, K.fy * s,
        s * (K.cx + 0.5) - 0.5, s * (K.cy + 0.5) - 0.5, K.dist,
    )  # fmt: skip
    return fine.normalized().astype(np.float32)


def default_board_pose(workcell: WorkcellSpec, size_m: tuple[float, float]) -> np.ndarray:
    """(4, 4) T_workcell_board: a tote's board lies on the floor's center, print up; a
    shelf bin's hangs on the shelf's front face just below the bin's opening, print toward
    the robot (inside the bin the walls would hide it from most calibration stations)."""
    w, h = size_m
    W, D, H = workcell.size
    if workcell.kind == "tote":
        R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # x = x, y = -y, z = down
        return make_pose(R, [-w / 2, h / 2, PLATE_M])
    R = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # x = x, y = down, z = +y (the face)
    return make_pose(R, [-w / 2, -D / 2 - PLATE_M, -0.02])


@dataclass
class SimBoard:
    """A board lying in the simulated workcell; see the module docstring."""

    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float
    dictionary: str
    legacy: bool
    T_workcell_board: np.ndarray = field(repr=False)

    @classmethod
    def from_options(cls, board: Any, pose: Any, workcell: WorkcellSpec) -> SimBoard:
        """board: a board.json path or its contents; pose: (4, 4) T_workcell_board or None
        for `default_board_pose`."""
        if isinstance(board, str | Path):
            try:
                board = json.loads(Path(board).read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise RobotIOError(
                    f"simulated board: cannot read board file {board}: {e}"
                ) from None
        if not isinstance(board, dict) or any(k not in board for k in BOARD_KEYS):
            raise RobotIOError(
                f"simulated board: expected a board.json with {', '.join(BOARD_KEYS)}, got "
                f"{sorted(board) if isinstance(board, dict) else type(board).__name__}"
            )
        if not isinstance(getattr(cv2.aruco, str(board["dictionary"]), None), int):
            raise RobotIOError(f"simulated board: unknown dictionary {board['dictionary']!r}")
        sx, sy = int(board["squares_x"]), int(board["squares_y"])
        sq, mk = float(board["square_m"]), float(board["marker_m"])
        if pose is None:
            T = default_board_pose(workcell, (sx * sq, sy * sq))
        else:
            T = np.asarray(pose, dtype=np.float64)
            if T.shape != (4, 4):
                raise RobotIOError(f"simulated board: expected a (4, 4) board_pose, got {T.shape}")
        return cls(sx, sy, sq, mk, str(board["dictionary"]), bool(board["legacy"]), T)

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    def texture(self) -> np.ndarray:
        return _texture(
            self.squares_x, self.squares_y, self.marker_m / self.square_m, self.dictionary,
            self.legacy,
        )  # fmt: skip

    def composite(self, r: Any, world: Any, T_world_camera: np.ndarray, K: Intrinsics) -> None:
        """Draw the board into `r` (a robot_io.sim.world.Render, changed in place)."""
        T_world_board = world.T_world_workcell @ self.T_workcell_board
        T_board_cam = invert(T_world_board) @ np.asarray(T_world_camera, np.float64)
        w, h = self.size_m
        corners = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], np.float64)
        T_cam_board = invert(T_board_cam)
        rect = world._face_rect(corners @ T_cam_board[:3, :3].T + T_cam_board[:3, 3], K)
        if rect is None:
            return
        r0, r1, c0, c1 = rect
        s = SUPERSAMPLE
        if K.distorted:
            xy = _subpixel_normalized(K, s)[r0 * s : r1 * s, c0 * s : c1 * s]
            x, y = xy[..., 0].astype(np.float64), xy[..., 1].astype(np.float64)
        else:
            u = c0 + (np.arange((c1 - c0) * s) + 0.5) / s - 0.5
            v = r0 + (np.arange((r1 - r0) * s) + 0.5) / s - 0.5
            x, y = np.meshgrid((u - K.cx) / K.fx, (v - K.cy) / K.fy)
        R, o = T_board_cam[:3, :3], T_board_cam[:3, 3]
        dz = R[2, 0] * x + R[2, 1] * y + R[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / dz  # ray parameter = z-depth (directions have z = 1)
        X = o[0] + t * (R[0, 0] * x + R[0, 1] * y + R[0, 2])
        Y = o[1] + t * (R[1, 0] * x + R[1, 1] * y + R[1, 2])
        scene = r.depth[r0:r1, c0:c1].astype(np.float64)
        scene = np.where(scene > 0, scene, np.inf)
        scene_sub = np.repeat(np.repeat(scene, s, axis=0), s, axis=1)
        front = (t > 0) & (X >= 0) & (w >= X) & (Y >= 0) & (h >= Y) & (t < scene_sub)
        if not front.any():
            return
        # print (or the plate's back when the camera is behind the board plane), lit
        seen_front = o[2] < 0
        if seen_front:
            texel = self.square_m / TEXELS_PER_SQUARE
            mx = (np.where(front, X, 0.0) / texel - 0.5).astype(np.float32)
            my = (np.where(front, Y, 0.0) / texel - 0.5).astype(np.float32)
            albedo = cv2.remap(
                self.texture(), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
        else:
            albedo = np.full(front.shape, PLATE_BACK, np.float32)
        L = world.light
        normal = T_world_board[:3, :3] @ np.array([0.0, 0.0, -1.0 if seen_front else 1.0])
        shade = L.ambient + (1.0 - L.ambient) * max(float(normal @ L.direction), 0.0)
        gain = shade * L.gain * np.asarray(L.rgb, np.float64)  # (3,)
        hh, ww = r1 - r0, c1 - c0
        below = np.repeat(np.repeat(r.color[r0:r1, c0:c1].astype(np.float64), s, 0), s, 1)
        sub = np.where(front[..., None], albedo[..., None].astype(np.float64) * gain, below)
        color = sub.reshape(hh, s, ww, s, 3).mean(axis=(1, 3))
        r.color[r0:r1, c0:c1] = np.clip(np.rint(color), 0, 255).astype(np.uint8)
        center = front[s // 2 :: s, s // 2 :: s]  # the pixel centers' sub-samples
        t_center = t[s // 2 :: s, s // 2 :: s]
        r.depth[r0:r1, c0:c1][center] = t_center[center].astype(np.float32)
        r.instance[r0:r1, c0:c1][center] = 0
        r.material[r0:r1, c0:c1][center] = MATERIAL_IDS["paper"]
        covered = np.zeros(r.depth.shape, bool)
        covered[r0:r1, c0:c1] = center
        flat = covered.ravel()
        if len(r.highlight_idx):
            keep = ~flat[r.highlight_idx]
            r.highlight_idx, r.highlight = r.highlight_idx[keep], r.highlight[keep]
        if len(r.behind_idx):
            keep = ~flat[r.behind_idx]
            r.behind_idx, r.behind_depth = r.behind_idx[keep], r.behind_depth[keep]
