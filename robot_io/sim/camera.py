"""The simulated RGB-D camera: renders `SimWorld` from the arm's true pose with a sensor model.

    cam = SimCamera(SimCameraConfig(workcell="tote", lighting_change=0.3))
    with cam:
        cam.follow(arm, T_tool_camera)     # or cam.set_pose(T_world_camera)
        cam.world.begin_pass("round"); cam.world.place(["soda_can"])
        frame = cam.read()                 # frame.ground_truth["mask"], ["depth"]

With a `SimArm` the camera renders from `arm.true_tool_pose() @ T_tool_camera` (the pose
with the arm's repeatability error) while the collector records the reported pose, so the
labeler sees a realistic pose error. `frame.T_world_camera` is left None, like a real camera.

A real sensor's harder effects are options, all off by default: IR projector shadows
(projector_offset_m, robot_io.sim.projector), an active stereo camera's band of no depth
along the image side its second imager does not see (stereo_band_m, also there), a range
scale that drifts between the passes (range_drift), spatially correlated depth noise and
planar bias (depth_correlated_sigma_m, depth_bias_m; robot_io.sim.sensor), auto-exposure and
white balance drift (exposure_drift, robot_io.sim.exposure), a person's or the arm's shadow
(local_shadow, robot_io.sim.shadows), things outside the workcell that change between passes
(outside_changes, robot_io.sim.outside), lens distortion (dist), and, with an arm that still
settles (SimArm settle_m), motion during the exposure_s exposure (robot_io.sim.motion).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from robot_io.devices import Arm, Camera
from robot_io.errors import RobotIOError
from robot_io.sim import exposure
from robot_io.sim.board import SimBoard
from robot_io.sim.motion import settle_blur
from robot_io.sim.projector import projector_shadow, second_imager_band
from robot_io.sim.sensor import SensorModel, SensorParams
from robot_io.sim.world import SimWorld, _camera_dirs, _magnitude
from robot_io.types import Intrinsics, RGBDFrame, WorkcellSpec


@dataclass
class SimCameraConfig:
    """Options of the simulated camera; every condition the labeler benchmark toggles.

    workcell: "shelf_bin" or "tote" (its default WorkcellSpec). Intrinsics default to a
    RealSense F200-like 640x480 color camera; dist: its lens distortion k1 k2 p1 p2 k3
    (OpenCV), all zero by default. noise=False turns the whole sensor model off (exact depth
    everywhere, no holes, no range limit, noise-free color); lighting changes stay, they are
    the world's, and so do the real-sensor options that are not noise (projector shadows,
    exposure drift, settling motion), so each can be seen alone. depth_noise_scale
    multiplies the depth noise (2.0 = "depth noise doubled"). lighting_change: 0 = none,
    ~0.3 = a clear exposure/light change in the object rounds. background_shift_m /
    background_shift_deg: rigid displacement of the workcell and its objects in the object
    rounds (0 = none; a [lo, hi] pair = drawn per round). local_shadow: 0 = none, 1 = a
    person's or the arm's soft shadow across part of the workcell in object rounds
    (robot_io.sim.shadows). outside_changes: things outside the workcell that appear, move
    and disappear between passes (robot_io.sim.outside). projector_offset_m: the IR
    projector's offset along the camera's x axis (0 = no projector shadows;
    robot_io.sim.projector). stereo_band_m: the second imager's offset along the camera's x
    axis, for the band of no depth along the image side it does not see (0 = none; > 0: the
    D400's band on the left; robot_io.sim.projector.second_imager_band). range_drift: the
    share of the range by which object rounds read depth farther or nearer than the
    background pass (0 = none; a [lo, hi] pair = drawn per round, either sign; a sensor's
    range scale that drifts as it warms up). exposure_drift: 0 = fixed exposure and white
    balance, 1 = auto-exposure/white-balance drift of the magnitudes of
    robot_io.sim.exposure. exposure_s: exposure time, which matters only while a SimArm
    still settles (robot_io.sim.motion). threads: ray-casting threads (1 = one core, 0 =
    all). analytic_workcell: intersect the workcell's faces exactly in numpy (fast) instead
    of ray casting them too (reference; see robot_io.sim.world). full_masks: also give each
    object's full silhouette (ground_truth "full", clutter sessions: the amodal masks
    occlusion is measured against). The remaining fields tune the sensor model (see
    SensorParams; depth_correlated_sigma_m and depth_bias_m: stereo noise and bias, 0 =
    off).

    Calibration truth (all None by default): board: a board.json path (or its contents)
    of a ChArUco board to lay in the workcell, board_pose: its (4, 4) T_workcell_board
    (default: robot_io.sim.board.default_board_pose); mount: the camera's true (4, 4)
    T_tool_camera on the flange (default: whatever follow() is given, i.e. the collector's
    hand-eye); workcell_pose: the workcell's true (4, 4) T_world_workcell (default: the
    WorkcellSpec's nominal pose). They let a calibration be checked against known truth.
    """

    workcell: str = "shelf_bin"
    width: int = 640
    height: int = 480
    fx: float = 615.0
    fy: float = 615.0
    cx: float = 319.5
    cy: float = 239.5
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    seed: int = 0
    noise: bool = True
    depth_noise_scale: float = 1.0
    lighting_change: float = 0.0
    background_shift_m: float | tuple[float, float] = 0.0
    background_shift_deg: float | tuple[float, float] = 1.0
    local_shadow: float = 0.0
    outside_changes: bool = False
    projector_offset_m: float = 0.0
    stereo_band_m: float = 0.0
    range_drift: float | tuple[float, float] = 0.0
    exposure_drift: float = 0.0
    exposure_s: float = 0.02
    min_range: float = 0.2
    max_range: float = 1.2
    depth_sigma_m: float = 0.001
    edge_hole_prob: float = 0.7
    dropout: float = 0.003
    transparent_return_prob: float = 0.6
    color_sigma: float = 2.0
    blur_sigma: float = 0.6
    depth_correlated_sigma_m: float = 0.0
    depth_correlation_px: float = 40.0
    depth_bias_m: float = 0.0
    threads: int = 1
    analytic_workcell: bool = True
    full_masks: bool = False
    board: Any = None
    board_pose: Any = None
    mount: Any = None
    workcell_pose: Any = None

    def sensor_params(self) -> SensorParams:
        names = {f.name for f in dataclasses.fields(SensorParams)}
        return SensorParams(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(
            self.width, self.height, self.fx, self.fy, self.cx, self.cy, tuple(self.dist)
        )


def _pose(value: Any) -> np.ndarray:
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4):
        raise RobotIOError(f"expected a (4, 4) pose, got shape {T.shape}")
    return T


class SimCamera(Camera):
    """A ray-cast RGB-D camera over a `SimWorld`; see the module docstring."""

    Config = SimCameraConfig

    def __init__(self, config: SimCameraConfig | None = None, **options: Any) -> None:
        self.config = dataclasses.replace(config or SimCameraConfig(), **options)
        c = self.config
        if c.width <= 0 or c.height <= 0:
            raise RobotIOError(f"expected a positive image size, got {c.width}x{c.height}")
        if not 0 < c.min_range < c.max_range:
            raise RobotIOError(
                f"expected 0 < min_range < max_range, got {c.min_range}, {c.max_range}"
            )
        workcell = WorkcellSpec.default(c.workcell)
        if c.workcell_pose is not None:
            workcell = dataclasses.replace(workcell, T_world_workcell=_pose(c.workcell_pose))
        self.world = SimWorld(
            workcell,
            seed=c.seed,
            lighting_change=c.lighting_change,
            background_shift_m=c.background_shift_m,
            background_shift_deg=c.background_shift_deg,
            local_shadow=c.local_shadow,
            outside_changes=c.outside_changes,
            threads=c.threads,
            analytic_workcell=c.analytic_workcell,
        )
        if c.exposure_drift < 0 or c.exposure_s <= 0:
            raise RobotIOError(
                f"expected exposure_drift >= 0 and exposure_s > 0, got {c.exposure_drift}, "
                f"{c.exposure_s}"
            )
        self.sensor = SensorModel(c.sensor_params(), c.width, c.height, seed=c.seed)
        self.board = (
            None if c.board is None else SimBoard.from_options(c.board, c.board_pose, workcell)
        )
        self.mount = None if c.mount is None else _pose(c.mount)
        self._rng = np.random.default_rng([c.seed, 0xCA3])  # exposure jitter, motion holes
        self._pass_exposure: tuple[tuple, tuple[float, np.ndarray]] | None = None
        self._connected = False
        self._arm: Arm | None = None
        self._T_tool_camera: np.ndarray | None = None
        self._T_world_camera: np.ndarray | None = None
        self.frames_read = 0

    def __repr__(self) -> str:
        return f"SimCamera(workcell={self.config.workcell!r}, seed={self.config.seed})"

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def intrinsics(self) -> Intrinsics:
        return self.config.intrinsics

    def info(self) -> dict[str, str]:
        return {"model": "robolabel-sim", "serial": "sim-0000"}

    def follow(self, arm: Arm, T_tool_camera: np.ndarray) -> None:
        """Render from the arm's true tool pose (SimArm) or its reported one, @ T_tool_camera
        (@ the configured true `mount` instead, when there is one)."""
        self._arm = arm
        self._T_tool_camera = (
            self.mount if self.mount is not None else np.asarray(T_tool_camera, dtype=np.float64)
        )
        self._T_world_camera = None

    def set_pose(self, T_world_camera: np.ndarray) -> None:
        """Render from a fixed (4, 4) camera pose instead of following an arm."""
        self._T_world_camera = np.asarray(T_world_camera, dtype=np.float64)
        self._arm = None

    def current_pose(self) -> np.ndarray:
        """(4, 4) T_world_camera the next read() renders from."""
        if self._T_world_camera is not None:
            return self._T_world_camera
        if self._arm is None or self._T_tool_camera is None:
            raise RobotIOError(
                "SimCamera has no pose: call follow(arm, T_tool_camera) or set_pose(T_world_camera)"
            )
        true_pose = getattr(self._arm, "true_tool_pose", None)
        T_world_tool = true_pose() if callable(true_pose) else self._arm.tool_pose()
        return T_world_tool @ self._T_tool_camera

    def exposure_lut(self) -> np.ndarray | None:
        """(256, 1, 3) uint8 color table of this frame's exposure and white balance (drawn
        per pass from (seed, pass), jittered per frame), None without exposure_drift."""
        s = self.config.exposure_drift
        if s <= 0:
            return None
        key = (self.world.pass_kind, self.world.pass_index)
        if self._pass_exposure is None or self._pass_exposure[0] != key:
            index = -1 if key[1] is None else int(key[1])
            rng = np.random.default_rng([self.config.seed, 0xAE, index + 1])
            self._pass_exposure = (key, exposure.draw_pass_setting(rng, s))
        gain, wb = exposure.jitter(self._rng, s, *self._pass_exposure[1])
        return exposure.lut(gain, tuple(wb))

    def range_drift(self) -> float:
        """The share of its range by which this pass reads every depth farther (< 0:
        nearer): 0 in the background pass; in a round, drawn per round from (seed, round)
        within the range_drift magnitudes, either sign (a sensor warming up between
        the passes)."""
        d = self.config.range_drift
        if np.max(d) == 0 or self.world.pass_kind != "round":
            return 0.0
        index = -1 if self.world.pass_index is None else int(self.world.pass_index)
        rng = np.random.default_rng([self.config.seed, 0xD1F7, index + 1])
        sign = rng.choice([-1.0, 1.0])
        return float(sign * _magnitude(d, rng))

    def _exposure_poses(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(T_world_camera at the exposure's start, at its end) while the arm settles."""
        arm = self._arm
        if self._T_world_camera is not None or arm is None or not getattr(arm, "settling", False):
            return None
        e = self.config.exposure_s
        return tuple(arm.true_tool_pose(dt) @ self._T_tool_camera for dt in (-e / 2, e / 2))

    def read(self) -> RGBDFrame:
        """One frame with the sensor model; ground_truth = {"mask": visible instance mask
        (uint8, k = k-th placed object), "depth": exact depth}, at the mid-exposure pose;
        with full_masks also "full": (N, H, W) bool, object k's whole silhouette in row k-1."""
        self._require_connected()
        c, K = self.config, self.intrinsics
        T = self.current_pose()
        r = gt = self.world.render_full(T, K)
        if self.board is not None:  # the board is part of the scene: shadows and blur apply
            self.board.composite(r, self.world, T, K)
        shadow = None
        if c.projector_offset_m != 0:
            shadow = projector_shadow(self.world, T, K, r, c.projector_offset_m)
        motion = self._exposure_poses()
        if motion is not None:
            p = self.sensor.params
            r = settle_blur(r, K, T, *motion, self._rng, p.edge_jump_m, p.edge_jump_rel)
        lut = self.exposure_lut()
        if c.noise:
            xy = _camera_dirs(K).reshape(K.height, K.width, 3)[..., :2]
            depth = self.sensor.depth(r, xy)
            color = self.sensor.color(r, lut)
        else:
            depth = r.depth.copy()
            color = r.color if lut is None else cv2.LUT(r.color, lut)
        if shadow is not None:
            depth[shadow] = 0.0
        if c.stereo_band_m != 0:
            depth[second_imager_band(r.depth, K, c.stereo_band_m)] = 0.0
        drift = self.range_drift()
        if drift:
            depth *= np.float32(1.0 + drift)
        self.frames_read += 1
        truth = {"mask": gt.instance, "depth": gt.depth}
        if c.full_masks:
            truth["full"] = self.world.silhouettes(T, K)
        return RGBDFrame(
            color=color,
            depth=depth,
            intrinsics=self.intrinsics,
            T_world_camera=None,
            timestamp=time.time(),
            device=self.info(),
            ground_truth=truth,
        )
