"""RealSenseCamera: an Intel RealSense RGB-D camera, live or from a recording, via pyrealsense2.

    cam = make_camera("realsense", {"serial": "728612070259"})        # live
    cam = make_camera("realsense", {"file": "session.db3"})           # a recording
    with cam:
        frame = cam.read()   # color uint8 RGB, depth float32 m registered to color

Live: an `rs.pipeline` started from an `rs.config` (`enable_device(serial)`), every
frameset passed through `rs.align(rs.stream.color)`, so depth leaves this module in the
color camera's pixels. (Depth that already has the color stream's intrinsics and identity
extrinsics passes unchanged: rs.align would still move some pixels by one through float
rounding at pixel borders.) A recording: the same streams, the same alignment, read by
`rs_playback.RecordingReader` from the playback device's sensors instead of a pipeline,
whose syncer pairs frames by a wall-clock rule that changes with the machine's load.
Intrinsics are the color stream's, with its distortion
coefficients (see `stream_distortion`); the depth scale is the depth sensor's
(`get_depth_scale()`), depth = z16 * depth_scale, 0 = no return. `timestamp` is the color
frame's, `depth_timestamp` the depth frame's, in seconds. `collect --intrinsics FILE`
replaces these factory intrinsics by a calibration of this camera.

What differs between the two:
- live: depth z16 and color rgb8 at (width, height, fps) from the config; after
  `warmup_frames` frames (auto-exposure converging), the color sensor's auto-exposure and
  auto white balance are switched off and the exposure / white balance held at the config's
  values, or at the values the camera converged to (read from the last warm-up frame's
  metadata when it carries them) when the config leaves them at 0, so the background pass
  and the object rounds see the same exposure. `settings` reports what was locked;
  read_settings() / apply_settings() read every image setting (exposure, gain, white
  balance, depth preset, emitter, laser power) for session.json and set them again on
  `--resume`, so a resumed session sees the exposure of its first run.
- playback: streams, resolution and rate are the recording's (width/height/fps are not
  applied; the color stream may be rgb8, bgr8, rgba8 or bgra8); every color frame of the
  file comes out once, in file order, with the depth frame nearest to it in time, whatever
  the machine's load (see robot_io/backends/rs_playback.py); options are read-only, so
  nothing is locked. After the last frameset, read() raises RobotIOError("... end of
  recording FILE").
pyrealsense2 is imported in connect() only.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from robot_io.backends.rs_playback import RecordingReader, same_geometry
from robot_io.devices import Camera
from robot_io.errors import ConnectionLostError, FrameTimeoutError, RobotIOError
from robot_io.types import Intrinsics, RGBDFrame


@dataclass
class RealSenseConfig:
    """Options of a RealSense camera.

    serial: the camera to open ("" = the first one found). file: a recording (.bag, .db3) to
    play instead of a live camera. width, height, fps: live stream mode of both depth and
    color. lock_exposure: hold color exposure and white balance fixed after warm-up.
    exposure: color exposure in the SDK's unit for the color sensor (`rs.option.exposure`;
    a D435 RGB camera defaults to 156), 0 = keep the converged value. white_balance: Kelvin,
    0 = keep the converged value. warmup_frames: live frames dropped before locking. timeout_s: longest
    wait for one frameset.
    """

    serial: str = ""
    file: str = ""
    width: int = 640
    height: int = 480
    fps: int = 30
    lock_exposure: bool = True
    exposure: float = 0.0
    white_balance: float = 0.0
    warmup_frames: int = 30
    timeout_s: float = 5.0


def _import_rs():
    try:
        import pyrealsense2 as rs
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise RobotIOError(
            f"RealSenseCamera needs pyrealsense2 ({e}); install it with `pip install robolabel[realsense]`"
        ) from e
    return rs


def stream_distortion(rs: Any, k: Any, source: str) -> tuple[float, ...]:
    """OpenCV's k1 k2 p1 p2 k3 of a stream's rs.intrinsics.

    none: all zero. brown_conrady: OpenCV's model as is. inverse_brown_conrady: what D400
    color streams report; the coefficients are in practice the forward (OpenCV) model: the
    SDK labels L515 color the same way and changed it to brown_conrady in 2.45 without
    changing the coefficients (librealsense #8753, #9097, #13833). modified_brown_conrady:
    tangential terms applied after the radial ones, equal to OpenCV's to second order in the
    (small) p1, p2. Fisheye models (kannala_brandt4, ftheta) are refused: robolabel models
    Brown-Conrady only.
    """
    model = k.model
    if model == rs.distortion.none:
        return (0.0, 0.0, 0.0, 0.0, 0.0)
    if model in (
        rs.distortion.brown_conrady,
        rs.distortion.inverse_brown_conrady,
        rs.distortion.modified_brown_conrady,
    ):
        return tuple(float(v) for v in list(k.coeffs)[:5])
    raise RobotIOError(
        f"the color stream of {source} reports {str(model).rsplit('.', 1)[-1]} distortion; "
        "robolabel models Brown-Conrady (k1 k2 p1 p2 k3) only"
    )


def lock_color_settings(
    sensor: Any, frame: Any = None, exposure: float = 0.0, white_balance: float = 0.0
) -> dict[str, Any]:
    """Switch a color sensor's auto-exposure and auto white balance off and hold them.

    Each value is `exposure` / `white_balance` when > 0, else what the camera converged to:
    the frame's metadata (actual_exposure, white_balance) when `frame` carries it, else the
    sensor's current option value; clipped to the option's range. Options the sensor lacks
    are reported as None. Returns {"locked": True, "exposure": ..., "white_balance": ...}
    with the values read back from the sensor.
    """
    rs = _import_rs()
    out: dict[str, Any] = {"locked": True}
    for auto, option, meta, wanted, name in (
        (
            rs.option.enable_auto_exposure,
            rs.option.exposure,
            rs.frame_metadata_value.actual_exposure,
            exposure,
            "exposure",
        ),
        (
            rs.option.enable_auto_white_balance,
            rs.option.white_balance,
            rs.frame_metadata_value.white_balance,
            white_balance,
            "white_balance",
        ),
    ):
        if not sensor.supports(option):
            out[name] = None
            continue
        if wanted > 0:
            target = float(wanted)
        elif frame and frame.supports_frame_metadata(meta):
            target = float(frame.get_frame_metadata(meta))
        else:
            target = float(sensor.get_option(option))
        if sensor.supports(auto):
            sensor.set_option(auto, 0)
        r = sensor.get_option_range(option)
        target = float(min(max(target, r.min), r.max))
        try:
            sensor.set_option(option, target)
        except RuntimeError as e:
            raise RobotIOError(
                f"failed to set color {name}={target} (range {r.min}..{r.max}): {e}"
            ) from e
        out[name] = float(sensor.get_option(option))
    return out


class RealSenseCamera(Camera):
    """A RealSense camera or recording; see the module docstring."""

    Config = RealSenseConfig

    def __init__(self, config: RealSenseConfig | None = None, **options: Any) -> None:
        self.config = dataclasses.replace(config or RealSenseConfig(), **options)
        c = self.config
        if not c.file and (c.width <= 0 or c.height <= 0 or c.fps <= 0):
            raise RobotIOError(
                f"expected a positive live mode, got {c.width}x{c.height} @ {c.fps} fps"
            )
        self._pipeline: Any = None  # live
        self._align: Any = None  # live, when depth and color geometries differ
        self._reader: RecordingReader | None = None  # a recording
        self._intrinsics: Intrinsics | None = None
        self._depth_scale = 0.0
        self._color_format = ""
        self._info: dict[str, str] = {}
        self.settings: dict[str, Any] = {}
        self._ended = False
        self.frames_read = 0

    def __repr__(self) -> str:
        what = (
            f"file={self.config.file!r}" if self.config.file else f"serial={self.config.serial!r}"
        )
        return f"RealSenseCamera({what})"

    # -- connection ---------------------------------------------------------------------

    def connect(self) -> None:
        if self.is_connected:
            return
        rs = _import_rs()
        c = self.config
        try:
            self._start(rs)
            if not c.file:
                self._warm_up_and_lock()
        except Exception as e:
            self.disconnect()
            if isinstance(e, RobotIOError):
                raise
            raise RobotIOError(f"{self} failed to start: {e}") from e

    def _start(self, rs: Any) -> None:
        c = self.config
        if c.file:
            if not os.path.isfile(c.file):
                raise RobotIOError(
                    f"expected a RealSense recording (.bag/.db3) at {c.file}, found no file"
                )
            self._reader = reader = RecordingReader(rs, c.file)
            device, depth, color = reader.device, reader.depth_profile, reader.color_profile
        else:
            cfg = rs.config()
            if c.serial:
                cfg.enable_device(c.serial)
            cfg.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
            cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
            pipeline = rs.pipeline()
            try:
                cfg.resolve(rs.pipeline_wrapper(pipeline))
            except RuntimeError as e:
                raise RobotIOError(self._resolve_error(rs, e)) from e
            profile = pipeline.start(cfg)
            self._pipeline = pipeline
            device = profile.get_device()
            color = profile.get_stream(rs.stream.color).as_video_stream_profile()
            depth = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        if depth.format() != rs.format.z16:
            raise RobotIOError(
                f"expected a z16 depth stream, got {depth.format()} in {self._source()}"
            )
        fmt = str(color.format()).rsplit(".", 1)[-1]
        if fmt not in ("rgb8", "bgr8", "rgba8", "bgra8"):
            raise RobotIOError(
                f"expected an rgb8/bgr8/rgba8/bgra8 color stream, got {fmt} in {self._source()}"
            )
        self._color_format = fmt
        k = color.get_intrinsics()
        self._intrinsics = Intrinsics(
            k.width, k.height, float(k.fx), float(k.fy), float(k.ppx), float(k.ppy),
            stream_distortion(rs, k, self._source()),
        )  # fmt: skip
        self._depth_scale = float(device.first_depth_sensor().get_depth_scale())
        if not self._depth_scale > 0:
            raise RobotIOError(
                f"expected a positive depth scale, got {self._depth_scale} from {self._source()}"
            )

        def info(field: Any) -> str:
            return device.get_info(field) if device.supports(field) else ""

        self._info = {
            "model": info(rs.camera_info.name),
            "serial": info(rs.camera_info.serial_number),
        }
        self._firmware = info(rs.camera_info.firmware_version)
        self._ended = False
        self.frames_read = 0
        if c.file:
            self.settings = {"locked": False, "reason": "playback: options are the recording's"}
            reader.start()
        else:
            # Depth already in the color camera's geometry (same intrinsics, identity
            # extrinsics) passes through unchanged: rs.align would still move some pixels by
            # one, through float rounding at pixel borders.
            self._align = None if same_geometry(depth, color) else rs.align(rs.stream.color)
            self.settings = {}

    def _resolve_error(self, rs: Any, e: Exception) -> str:
        c = self.config
        found = [
            f"{d.get_info(rs.camera_info.name)} {d.get_info(rs.camera_info.serial_number)}"
            for d in rs.context().query_devices()
        ]
        want = f"serial {c.serial!r}" if c.serial else "any camera"
        return (
            f"no RealSense device streams depth z16 + color rgb8 at {c.width}x{c.height} @ {c.fps} fps "
            f"({want}); found {found or 'no devices'} ({e})"
        )

    def _warm_up_and_lock(self) -> None:
        c = self.config
        last = None
        for _ in range(max(c.warmup_frames, 1 if c.lock_exposure else 0)):
            ok, fs = self._pipeline.try_wait_for_frames(int(c.timeout_s * 1000))
            if not ok:
                raise ConnectionLostError(
                    f"{self} sent no frames within {c.timeout_s} s during warm-up"
                )
            last = fs
        if not c.lock_exposure:
            self.settings = {"locked": False, "reason": "lock_exposure=False"}
            return
        sensor = self._pipeline.get_active_profile().get_device().first_color_sensor()
        color = last.get_color_frame() if last is not None else None
        self.settings = lock_color_settings(sensor, color, c.exposure, c.white_balance)

    def disconnect(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        reader, self._reader = self._reader, None
        self._align = None
        if reader is not None:
            reader.close()
        if pipeline is not None:
            with contextlib.suppress(RuntimeError):
                pipeline.stop()

    @property
    def is_connected(self) -> bool:
        return self._pipeline is not None or self._reader is not None

    # -- data ---------------------------------------------------------------------------

    @property
    def intrinsics(self) -> Intrinsics:
        self._require_connected()
        assert self._intrinsics is not None
        return self._intrinsics

    @property
    def depth_scale(self) -> float:
        """Meters per z16 unit, as the depth sensor reports it."""
        self._require_connected()
        return self._depth_scale

    @property
    def live(self) -> bool:
        return not self.config.file

    def _sensors(self) -> tuple[Any, Any]:
        """(color sensor, depth sensor) of the streaming device."""
        self._require_connected()
        device = self._pipeline.get_active_profile().get_device()
        color = next((s for s in device.query_sensors() if s.is_color_sensor()), None)
        depth = next((s for s in device.query_sensors() if s.is_depth_sensor()), None)
        return color, depth

    def read_settings(self) -> dict[str, Any]:
        """Exposure, gain, white balance (and their auto switches), depth preset, emitter
        and laser power, as set now (see robot_io/backends/rs_settings.py); {} for a
        recording, whose options are the recording's and cannot be set."""
        if self.config.file:
            return {}
        from robot_io.backends.rs_settings import read_settings

        return read_settings(*self._sensors())

    def apply_settings(self, settings: dict[str, Any]) -> None:
        """Set recorded settings again (after the warm-up lock of connect()); RobotIOError
        naming every option that did not take."""
        if not settings:
            return
        if self.config.file:
            raise RobotIOError(
                f"{self}: a recording's options cannot be set; the session recorded "
                f"{sorted(settings)} from a live camera"
            )
        from robot_io.backends.rs_settings import apply_settings

        apply_settings(*self._sensors(), settings)

    def info(self) -> dict[str, str]:
        out = (
            dict(self._info) if self._info else {"model": "RealSense", "serial": self.config.serial}
        )
        if self.config.file:
            out["file"] = str(self.config.file)
        return out

    def _source(self) -> str:
        return (
            f"recording {self.config.file}"
            if self.config.file
            else f"camera {self._info.get('serial') or self.config.serial or '(first found)'}"
        )

    def _live_frameset(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        c = self.config
        ok, frames = self._pipeline.try_wait_for_frames(int(c.timeout_s * 1000))
        if not ok:
            raise FrameTimeoutError(
                f"{self} sent no frameset within {c.timeout_s} s; check the USB 3 connection"
            )
        aligned = self._align.process(frames) if self._align is not None else frames
        depth_frame = aligned.get_depth_frame()
        color_frame = aligned.get_color_frame()
        if not depth_frame or not color_frame:
            raise RobotIOError(
                f"expected a depth and a color frame from {self._source()}, got {aligned.size()} frame(s)"
            )
        return (
            np.array(np.asanyarray(color_frame.get_data()), dtype=np.uint8, copy=True),
            np.asanyarray(depth_frame.get_data()),
            float(color_frame.get_timestamp()),
            float(depth_frame.get_timestamp()),
        )

    def _end_error(self) -> RobotIOError:
        lost = self._reader.unpaired_colors if self._reader is not None else 0
        return RobotIOError(
            f"no more frames: end of recording {self.config.file} after "
            f"{self.frames_read} frameset(s)"
            + (f" ({lost} color frame(s) without any depth frame)" if lost else "")
        )

    def read(self) -> RGBDFrame:
        """The next frameset, depth aligned to color (see the module docstring)."""
        self._require_connected()
        if self._ended:
            raise self._end_error()
        if self._reader is not None:
            fs = self._reader.next(self.config.timeout_s)
            if fs is None:
                self._ended = True
                raise self._end_error()
            color, z16 = fs.color, fs.z16
            color_ts, depth_ts = fs.color_timestamp_ms, fs.depth_timestamp_ms
        else:
            color, z16, color_ts, depth_ts = self._live_frameset()
        depth = z16.astype(np.float32) * np.float32(self._depth_scale)
        if self._color_format.startswith("bgr"):
            color = color[..., 2::-1]
        color = np.ascontiguousarray(color[..., :3])
        self.frames_read += 1
        return RGBDFrame(
            color=color,
            depth=depth,
            intrinsics=self.intrinsics,
            timestamp=color_ts / 1000.0,
            depth_timestamp=depth_ts / 1000.0,
            device={"model": self._info.get("model", ""), "serial": self._info.get("serial", "")},
        )
