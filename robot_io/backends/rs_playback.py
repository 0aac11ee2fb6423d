"""Reading a RealSense recording frame by frame, every frameset, whatever the machine's load.

`rs.pipeline` is not used for a recording: its syncer pairs depth and color by timestamp
with a wall-clock rule (a stream that has not arrived for some frame periods is given up),
so on a busy machine the framesets it hands out from one file differ from run to run, and
the last ones may never come out. Here the recording's playback device is opened sensor by
sensor with `set_real_time(False)`, in which librealsense hands each frame to the callback
and waits for it to return before it reads the next one (`playback_sensor::handle_frame`);
the first read waits until every sensor is started (frames of a sensor not started yet
are dropped: the pipeline, which starts its sensors one by one, loses them at random).
The callback pairs every color frame with the depth frame nearest to it in time (waiting for
the first depth frame at or after it), aligns the pair with `rs.align` when the geometries
differ, and queues numpy copies. Once the playback reports `stopped`, every frame of the file
has passed the callback: what is queued is all there is.

Backpressure: while `_QUEUED` framesets wait unread, the callback holds the playback for up
to `_HOLD_S` (librealsense gives up waiting on a callback after 10 s); after that it queues
anyway, so a slow reader costs memory, never frames.
"""

from __future__ import annotations

import collections
import contextlib
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from robot_io.errors import RobotIOError

_QUEUED = 4  # framesets read ahead before the callback holds the playback
_HOLD_S = 5.0  # longest hold, well inside librealsense's 10 s wait on a callback
_RECENT_DEPTH = 4  # depth frames kept as candidates for the next color frames


@dataclass(frozen=True)
class Frameset:
    """One color frame and the depth frame paired with it, depth in the color camera's pixels."""

    color: np.ndarray  # H x W x C uint8, the stream's own channel order
    z16: np.ndarray  # H x W uint16
    color_timestamp_ms: float
    depth_timestamp_ms: float


def same_geometry(depth: Any, color: Any) -> bool:
    """Whether depth pixels already are color pixels: equal intrinsics, identity extrinsics."""
    a, b = depth.get_intrinsics(), color.get_intrinsics()

    def key(k: Any) -> tuple:
        return (k.width, k.height, k.fx, k.fy, k.ppx, k.ppy, k.model, list(k.coeffs))

    e = depth.get_extrinsics_to(color)
    return (
        key(a) == key(b)
        and list(e.rotation) == [1, 0, 0, 0, 1, 0, 0, 0, 1]
        and not any(e.translation)
    )


class RecordingReader:
    """The framesets of one recording, in file order; see the module docstring."""

    def __init__(self, rs: Any, path: str) -> None:
        self._rs = rs
        self.path = path
        try:
            self.device = rs.context().load_device(path)
        except RuntimeError as e:
            raise RobotIOError(f"could not open {path} as a RealSense recording ({e})") from e
        self._playback = self.device.as_playback()
        self._playback.set_real_time(False)  # before any sensor starts: no frame skipped
        self.depth_profile, self.color_profile, self._sensors = self._choose_streams()
        self.aligned = not same_geometry(self.depth_profile, self.color_profile)
        self._align = rs.align(rs.stream.color) if self.aligned else None
        self._pair_queue = rs.frame_queue(1, keep_frames=True)
        self._partner: Any = None
        self._pairer = rs.processing_block(self._make_pair)
        self._pairer.start(self._pair_queue)
        self._lock = threading.Condition()
        self._queued: collections.deque[Frameset] = collections.deque()
        self._colors: list[Any] = []  # color frames waiting for a later depth frame
        self._depths: collections.deque[Any] = collections.deque(maxlen=_RECENT_DEPTH)
        self._played = self._stopped = self._closing = False
        self.unpaired_colors = 0
        self._started: list[Any] = []
        self._all_started = threading.Event()

    def _choose_streams(self) -> tuple[Any, Any, list[tuple[Any, list[Any]]]]:
        rs = self._rs
        chosen: dict[Any, tuple[Any, Any]] = {}
        for sensor in self.device.query_sensors():
            for p in sensor.get_stream_profiles():
                kind = p.stream_type()
                if kind in (rs.stream.depth, rs.stream.color) and kind not in chosen:
                    chosen[kind] = (sensor, p)
        missing = [
            n
            for k, n in ((rs.stream.depth, "depth"), (rs.stream.color, "color"))
            if k not in chosen
        ]
        if missing:
            raise RobotIOError(f"{self.path} holds no {' or '.join(missing)} stream")
        by_sensor: dict[int, tuple[Any, list[Any]]] = {}
        for sensor, p in chosen.values():
            by_sensor.setdefault(id(sensor), (sensor, []))[1].append(p)
        depth = chosen[rs.stream.depth][1].as_video_stream_profile()
        color = chosen[rs.stream.color][1].as_video_stream_profile()
        return depth, color, list(by_sensor.values())

    # -- playing ------------------------------------------------------------------------

    def start(self) -> None:
        """Start every sensor; the file is read from its first frame only once all are
        started (`_on_status`)."""
        self._playback.set_status_changed_callback(self._on_status)
        for sensor, profiles in self._sensors:
            sensor.open(profiles)
        try:
            for sensor, _ in self._sensors:
                sensor.start(self._on_frame)
                self._started.append(sensor)
        finally:
            self._all_started.set()

    def close(self) -> None:
        """Stop the playback and let go of every librealsense object (the callbacks refer
        back to this reader: a cycle through C++ that Python's collector cannot see)."""
        with self._lock:
            self._closing = True
            self._lock.notify_all()
        self._all_started.set()
        for sensor in self._started:
            with contextlib.suppress(RuntimeError):
                sensor.stop()
        for sensor, _ in self._sensors:
            with contextlib.suppress(RuntimeError):
                sensor.close()
        with self._lock:
            self._started, self._sensors = [], []
            self._colors, self._partner = [], None
            self._depths.clear()
        if self._playback is not None:
            self._playback.set_status_changed_callback(lambda status: None)
        self._pairer = self._pair_queue = self._align = None
        self._playback = self.device = None
        self.depth_profile = self.color_profile = None

    def _on_status(self, status: Any) -> None:
        """librealsense's playback thread. The playback starts reading the file when its
        first sensor starts, and drops the frames of a sensor not started yet: `playing`
        is raised on that thread just before the first read, so holding it here until
        every sensor is started loses no frame."""
        rs = self._rs
        if status == rs.playback_status.playing:
            self._all_started.wait(_HOLD_S)
        with self._lock:
            if status == rs.playback_status.playing:
                self._played = True
            elif status == rs.playback_status.stopped and self._played:
                self._stopped = True
            self._lock.notify_all()

    def _on_frame(self, frame: Any) -> None:
        """librealsense's playback thread: one frame, in file order."""
        rs = self._rs
        frame.keep()
        with self._lock:
            self._played = True
            if frame.profile.stream_type() == rs.stream.depth:
                self._depths.append(frame)
            else:
                self._colors.append(frame)
            ready = self._pair_ready()
            deadline = time.monotonic() + _HOLD_S
            while ready and len(self._queued) >= _QUEUED and not self._closing:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._lock.wait(left)
            self._queued.extend(ready)
            self._lock.notify_all()

    def _pair_ready(self, at_end: bool = False) -> list[Frameset]:
        """Framesets of the waiting color frames that have their depth frame (all, at the end)."""
        out = []
        while self._colors:
            c = self._colors[0]
            t = c.get_timestamp()
            later = any(d.get_timestamp() >= t for d in self._depths)
            if not later and not at_end:
                break
            self._colors.pop(0)
            if not self._depths:
                self.unpaired_colors += 1
                continue
            d = min(self._depths, key=lambda d: abs(d.get_timestamp() - t))
            out.append(self._frameset(c, d))
        return out

    def _make_pair(self, frame: Any, source: Any) -> None:
        source.frame_ready(source.allocate_composite_frame([frame, self._partner]))

    def _frameset(self, color: Any, depth: Any) -> Frameset:
        if self._align is None:
            c, d = color, depth
        else:
            self._partner = depth
            self._pairer.invoke(color)
            pair = self._pair_queue.wait_for_frame(int(_HOLD_S * 1000)).as_frameset()
            aligned = self._align.process(pair)
            c, d = aligned.get_color_frame(), aligned.get_depth_frame()
            self._partner = None
        return Frameset(
            color=np.array(np.asanyarray(c.get_data()), dtype=np.uint8, copy=True),
            z16=np.array(np.asanyarray(d.get_data()), dtype=np.uint16, copy=True),
            color_timestamp_ms=float(c.get_timestamp()),
            depth_timestamp_ms=float(d.get_timestamp()),
        )

    # -- reading ------------------------------------------------------------------------

    def next(self, timeout_s: float) -> Frameset | None:
        """The next frameset; None after the last one. RobotIOError when the playback
        produces nothing for `timeout_s` while it has not stopped."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                if self._queued:
                    out = self._queued.popleft()
                    self._lock.notify_all()
                    return out
                if self._stopped:
                    self._queued.extend(self._pair_ready(at_end=True))
                    if self._queued:
                        continue
                    return None
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RobotIOError(
                        f"recording {self.path} produced no frameset within {timeout_s} s"
                    )
                self._lock.wait(left)
