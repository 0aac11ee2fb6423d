"""Write a synthetic RealSense recording: `rs.software_device` frames through `rs.recorder`.

    write_rs_recording("synthetic.db3", depth_z16, color_rgb, depth_K, color_K, depth_scale=0.0005)

The file is a genuine librealsense recording (the recorder writes `.db3` since 2.58 and
rejects a `.bag` name; SDKs older than 2.58 cannot read it), so `RealSenseCamera(file=...)`
plays it through the same pipeline, `rs.align` and metadata as a camera's recording:
intrinsics per stream, the depth-to-color extrinsics, the depth scale (depth sensor option
`depth_units`), device name and serial, frame numbers and timestamps.

Frame k (0-based) gets frame number k + 1 and timestamp (k + 1) * 1000 / fps ms on the
hardware clock: librealsense's syncer pairs depth and color only when the timestamps fit
the frame numbers at the stream rate. Each pair is pushed, then the syncer drained, before
the next (a full queue drops frames before they are recorded).
"""

from __future__ import annotations

import gc
import os
from pathlib import Path

import numpy as np

from robot_io.errors import RobotIOError
from robot_io.types import Intrinsics


def frame_timestamps_ms(n: int, fps: int) -> list[float]:
    """Timestamps (ms) that `write_rs_recording` gives n frames at fps."""
    return [(k + 1) * 1000.0 / fps for k in range(n)]


def write_rs_recording(
    path: str | os.PathLike,
    depth: np.ndarray,
    color: np.ndarray,
    depth_intrinsics: Intrinsics,
    color_intrinsics: Intrinsics,
    *,
    depth_scale: float = 0.001,
    fps: int = 30,
    T_color_depth: np.ndarray | None = None,
    name: str = "Synthetic RealSense",
    serial: str = "000000000001",
    depth_offset_ms: float = 0.0,
) -> Path:
    """Record depth (N, Hd, Wd) uint16 z16 and color (N, Hc, Wc, 3) uint8 RGB frames.

    depth_intrinsics / color_intrinsics: each stream's model, Brown-Conrady with the
    Intrinsics' distortion coefficients (sizes must match the
    arrays). T_color_depth: (4, 4) pose of the depth camera in the color camera's frame
    (p_color = R p_depth + t, meters); identity by default. depth_offset_ms: the depth
    frames' timestamps this far after the color frames' (`frame_timestamps_ms`), as two
    sensors that do not expose together would stamp them. Returns the path (.db3).
    """
    import pyrealsense2 as rs

    path = Path(path)
    if path.suffix != ".db3":
        raise RobotIOError(
            f"expected a .db3 path (pyrealsense2 >= 2.58 records only .db3), got {path}"
        )
    depth = np.ascontiguousarray(depth)
    color = np.ascontiguousarray(color)
    n = len(depth)
    if (
        depth.dtype != np.uint16
        or depth.ndim != 3
        or depth.shape[1:] != (depth_intrinsics.height, depth_intrinsics.width)
    ):
        raise RobotIOError(
            f"expected depth uint16 (N, {depth_intrinsics.height}, {depth_intrinsics.width}), got {depth.dtype} {depth.shape}"
        )
    if color.dtype != np.uint8 or color.shape != (
        n,
        color_intrinsics.height,
        color_intrinsics.width,
        3,
    ):
        raise RobotIOError(
            f"expected color uint8 ({n}, {color_intrinsics.height}, {color_intrinsics.width}, 3), got {color.dtype} {color.shape}"
        )
    T = np.eye(4) if T_color_depth is None else np.asarray(T_color_depth, dtype=np.float64)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()

    def rs_intrinsics(k: Intrinsics) -> rs.intrinsics:
        i = rs.intrinsics()
        i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = k.width, k.height, k.fx, k.fy, k.cx, k.cy
        i.model = rs.distortion.brown_conrady
        i.coeffs = [float(v) for v in k.dist]  # OpenCV's k1 k2 p1 p2 k3
        return i

    def video_stream(
        kind: rs.stream, uid: int, k: Intrinsics, fmt: rs.format, bpp: int
    ) -> rs.video_stream:
        v = rs.video_stream()
        v.type, v.index, v.uid = kind, 0, uid
        v.width, v.height, v.fps, v.bpp, v.fmt = k.width, k.height, fps, bpp, fmt
        v.intrinsics = rs_intrinsics(k)
        return v

    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, name)
    dev.register_info(rs.camera_info.serial_number, serial)
    depth_sensor = dev.add_sensor("Stereo Module")
    color_sensor = dev.add_sensor("RGB Camera")
    depth_profile = depth_sensor.add_video_stream(
        video_stream(rs.stream.depth, 0, depth_intrinsics, rs.format.z16, 2)
    )
    color_profile = color_sensor.add_video_stream(
        video_stream(rs.stream.color, 1, color_intrinsics, rs.format.rgb8, 3)
    )
    depth_sensor.add_read_only_option(rs.option.depth_units, float(depth_scale))
    extrinsics = rs.extrinsics()
    extrinsics.rotation = [float(x) for x in T[:3, :3].T.ravel()]  # librealsense: column-major
    extrinsics.translation = [float(x) for x in T[:3, 3]]
    depth_profile.register_extrinsics_to(color_profile, extrinsics)
    dev.create_matcher(rs.matchers.default)

    recorder = rs.recorder(str(path), dev)
    sync = rs.syncer()
    keep: list[np.ndarray] = []  # pixel buffers must outlive the frames that point at them
    depth_sensor.open(depth_profile)
    color_sensor.open(color_profile)
    depth_sensor.start(sync)
    color_sensor.start(sync)
    try:
        for k, ts in enumerate(frame_timestamps_ms(n, fps)):
            for sensor, profile, pixels, bpp, stamp in (
                (depth_sensor, depth_profile, depth[k], 2, ts + depth_offset_ms),
                (color_sensor, color_profile, color[k], 3, ts),
            ):
                buf = np.ascontiguousarray(pixels).copy()
                keep.append(buf)
                f = rs.software_video_frame()
                f.pixels = buf
                f.stride = buf.shape[1] * bpp
                f.bpp = bpp
                f.timestamp = stamp
                f.domain = rs.timestamp_domain.hardware_clock
                f.frame_number = k + 1
                f.profile = profile.as_video_stream_profile()
                if bpp == 2:
                    f.depth_units = float(depth_scale)
                sensor.on_video_frame(f)
            while True:
                ok, _ = sync.try_wait_for_frames(50)
                if not ok:
                    break
    finally:
        depth_sensor.stop()
        color_sensor.stop()
        depth_sensor.close()
        color_sensor.close()
        del recorder  # closes the file
        del sync, depth_sensor, color_sensor, dev
        gc.collect()
    if not path.is_file():
        raise RobotIOError(f"expected rs.recorder to write {path}, found no file")
    return path
