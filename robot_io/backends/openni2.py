"""OpenNI2Camera: an OpenNI2 RGB-D sensor (PrimeSense, Asus Xtion, Orbbec) or an .oni recording.

    cam = make_camera("openni2", {})                                   # the first device
    cam = make_camera("openni2", {"file": "capture.oni"})              # a recording
    cam = make_camera("openni2", {"uri": "Dummy", "width": 320, "height": 240, "fx": 300, "fy": 300})

Through the `primesense` bindings (imported in connect() only) over the system OpenNI2
runtime: `openni2.initialize(library_path)` (Debian/Ubuntu: libopenni2-0 plus
libopenni2-dev for the unversioned libOpenNI2.so, in /usr/lib/x86_64-linux-gnu); URIs and
file names travel as bytes. A depth and a color stream are opened; OpenNI2 depth is uint16
millimeters (or 100 um units) and leaves as float32 meters, 0 = no return.

- Registration: with register_depth, live depth is registered to color by the device
  (`IMAGE_REGISTRATION_DEPTH_TO_COLOR`) when it supports it; `registration` says
  "hardware", "none" (the device cannot; depth is passed through as is, e.g. the Debian
  `Dummy` device) or "recorded" (an .oni plays back as it was recorded). Depth and color
  must have the same size.
- Pairing: depth and color are separate streams that OpenNI2 does not always sync (the
  Debian `Dummy` device runs them one frame apart). read() pairs them by timestamp: while
  the two frames at hand are more than `pair_tolerance_s` apart, the older one is dropped
  (counted in `unpaired_dropped`) and the next frame of its stream read. The frame carries
  both timestamps (`timestamp` color, `depth_timestamp` depth, seconds on the device clock).
- Mirroring is switched off on live streams; a stream that stays mirrored (a recording made
  mirrored, a device that cannot switch) is flipped back here.
- Intrinsics: OpenNI2 streams carry only a field of view. fx = W / (2 tan(hfov / 2)),
  fy = H / (2 tan(vfov / 2)), cx = W / 2, cy = H / 2: exactly the model of OpenNI2's own
  `convert_depth_to_world` (with y pointing down here). The color stream's field of view is
  used, the depth stream's if color has none. A device without any field of view (the
  `Dummy` device) needs fx and fy in the config (cx, cy default to the image center); given
  fx/fy (a calibration) always win over the field of view.
- Playback: an .oni is played in OpenNI2's manual mode (playback speed -1: the player hands
  out the next recorded frame only when a reader waits for one) so every frame comes out
  once, in order, none dropped; after the last depth/color pair, read() raises
  RobotIOError("... end of recording FILE"). Repeat stays on inside the player: without it,
  OpenNI2 2.2's player thread spins a core after the end of file. Seeking is never used
  (it deadlocks in playback).
- uri "" opens the first device OpenNI2 lists, leaving out recordings and `Dummy`, which
  OpenNI2 keeps listing once a process opened them (see `device_uris`).
- disconnect() waits 0.2 s between stopping the streams and closing them (as the Dummy
  driver needs), and closes a file device no sooner than 0.25 s after opening it: OpenNI2
  2.2's player thread, closed before it started, is killed instead of joined, and the
  runtime then segfaults at exit (seen here in about half of the runs of an open+close).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import math
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from robot_io.devices import Camera
from robot_io.errors import FrameTimeoutError, RobotIOError
from robot_io.types import Intrinsics, RGBDFrame

_STOP_SETTLE_S = 0.2
_FILE_THREAD_START_S = 0.25
_DEPTH_UNITS_M = {100: 0.001, 101: 0.0001}  # ONI_PIXEL_FORMAT_DEPTH_1_MM, _DEPTH_100_UM
_RGB888 = 200


@dataclass
class OpenNI2Config:
    """Options of an OpenNI2 camera.

    uri: the device ("" = the first one; "Dummy" = Debian's test device). file: an .oni
    recording to play instead. width, height, fps: live video mode of both streams (a
    recording keeps its own). library_path: folder of libOpenNI2.so. register_depth: ask the
    device to register depth to color. fx, fy, cx, cy: intrinsics override in pixels (0 =
    from the field of view; cx, cy = 0 mean the image center). timeout_s: longest wait for
    one depth + color pair. pair_tolerance_s: largest timestamp gap between the depth and
    the color frame of a pair (0 = half a frame period at the streams' rate).
    """

    uri: str = ""
    file: str = ""
    width: int = 640
    height: int = 480
    fps: int = 30
    library_path: str = "/usr/lib/x86_64-linux-gnu"
    register_depth: bool = True
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    timeout_s: float = 5.0
    pair_tolerance_s: float = 0.0


def load_openni2(library_path: str = OpenNI2Config.library_path) -> Any:
    """The initialized `primesense.openni2` module; RobotIOError naming what is missing."""
    try:
        from primesense import openni2
    except ImportError as e:
        raise RobotIOError(
            f"OpenNI2Camera needs the primesense bindings ({e}); `pip install robolabel[openni2]`"
        ) from e
    if not openni2.is_initialized():
        try:
            openni2.initialize(library_path)
        except Exception as e:
            raise RobotIOError(
                f"could not load the OpenNI2 runtime from {library_path} ({e}); "
                "on Debian/Ubuntu: apt-get install libopenni2-0 libopenni2-dev"
            ) from e
    return openni2


def device_uris(openni2: Any) -> list[str]:
    """URIs of the OpenNI2 devices present, as strings. OpenNI2 keeps every device a process
    opened in its list (recordings, the `Dummy` test driver): those are left out, so a
    recording or Dummy is opened only when asked for by name."""
    out = []
    for raw in openni2.Device.enumerate_uris():
        uri = _text(raw)
        if uri and uri != "Dummy" and not os.path.isfile(uri):
            out.append(uri)
    return out


def intrinsics_from_fov(width: int, height: int, hfov: float, vfov: float) -> Intrinsics:
    """Pinhole intrinsics of OpenNI2's field-of-view model (radians), principal point at
    the image center (W / 2, H / 2), as OpenNI2's coordinate converter assumes."""
    return Intrinsics(
        width,
        height,
        width / (2.0 * math.tan(hfov / 2.0)),
        height / (2.0 * math.tan(vfov / 2.0)),
        width / 2.0,
        height / 2.0,
    )


def _fov(stream: Any) -> tuple[float, float] | None:
    try:
        h, v = float(stream.get_horizontal_fov()), float(stream.get_vertical_fov())
    except Exception:
        return None
    return (h, v) if h > 0 and v > 0 else None


def _mirrored(stream: Any) -> bool:
    try:
        return bool(stream.get_mirroring_enabled())
    except Exception:
        return False


class OpenNI2Camera(Camera):
    """An OpenNI2 device or .oni recording; see the module docstring."""

    Config = OpenNI2Config

    def __init__(self, config: OpenNI2Config | None = None, **options: Any) -> None:
        self.config = dataclasses.replace(config or OpenNI2Config(), **options)
        self._openni2: Any = None
        self._device: Any = None
        self._depth: Any = None
        self._color: Any = None
        self._intrinsics: Intrinsics | None = None
        self._depth_unit = 0.0
        self._unmirror = {"depth": False, "color": False}
        self._frames_in_file = {"depth": 0, "color": 0}
        self._last_index = {"depth": 0, "color": 0}
        self._pending: dict[str, tuple[np.ndarray, int, int] | None] = {
            "depth": None,
            "color": None,
        }
        self.unpaired_dropped = {"depth": 0, "color": 0}
        self._fps = 0
        self._ended = False
        self._opened_at = 0.0
        self._streaming = False  # both streams started
        self._info: dict[str, str] = {}
        self.registration = ""
        self.frames_read = 0

    def __repr__(self) -> str:
        what = f"file={self.config.file!r}" if self.config.file else f"uri={self.config.uri!r}"
        return f"OpenNI2Camera({what})"

    # -- connection ---------------------------------------------------------------------

    def connect(self) -> None:
        if self.is_connected:
            return
        self._openni2 = load_openni2(self.config.library_path)
        try:
            self._open()
        except Exception as e:
            self.disconnect()
            if isinstance(e, RobotIOError):
                raise
            raise RobotIOError(f"{self} failed to start: {e}") from e

    def _open(self) -> None:
        openni2, c = self._openni2, self.config
        if c.file:
            if not os.path.isfile(c.file):
                raise RobotIOError(f"expected an .oni recording at {c.file}, found no file")
            self._device = openni2.Device.open_file(os.fsencode(c.file))
            self._opened_at = time.monotonic()
            self._device.playback.set_repeat_enabled(True)
            self._device.playback.set_speed(-1.0)
        else:
            uris = device_uris(openni2)
            uri = c.uri or (uris[0] if uris else "")
            if not uri:
                raise RobotIOError(
                    "no OpenNI2 device found (is it plugged in, and its driver installed?)"
                )
            try:
                self._device = openni2.Device(uri.encode())
            except Exception as e:
                raise RobotIOError(
                    f"could not open OpenNI2 device {uri} ({e}); devices found: {uris or 'none'}"
                ) from e
        dev = self._device
        d_info = dev.get_device_info()
        self._info = {"model": _text(d_info.name) or _text(d_info.vendor), "serial": self._serial()}
        self._info["uri"] = _text(d_info.uri)

        self._depth = dev.create_depth_stream()
        self._color = dev.create_color_stream()
        if self._depth is None or self._color is None:
            raise RobotIOError(
                f"expected a depth and a color sensor on {self._source()}, got depth={self._depth is not None} "
                f"color={self._color is not None}"
            )
        if not c.file:
            self._set_modes()
            self.registration = "none"
            if c.register_depth and dev.is_image_registration_mode_supported(
                openni2.IMAGE_REGISTRATION_DEPTH_TO_COLOR
            ):
                dev.set_image_registration_mode(openni2.IMAGE_REGISTRATION_DEPTH_TO_COLOR)
                self.registration = "hardware"
            # Not every driver syncs depth and color; frames are then paired as they come.
            with contextlib.suppress(Exception):
                dev.set_depth_color_sync_enabled(True)
            for s in (self._depth, self._color):
                # Where unsupported, mirroring is checked below and undone in software.
                with contextlib.suppress(Exception):
                    s.set_mirroring_enabled(False)
        else:
            self.registration = "recorded"
            self._frames_in_file = {
                "depth": self._depth.get_number_of_frames(),
                "color": self._color.get_number_of_frames(),
            }
        self._unmirror = {"depth": _mirrored(self._depth), "color": _mirrored(self._color)}

        dm, cm = self._depth.get_video_mode(), self._color.get_video_mode()
        if int(dm.pixelFormat) not in _DEPTH_UNITS_M:
            raise RobotIOError(
                f"expected depth in 1 mm or 100 um units, got {dm.pixelFormat} from {self._source()}"
            )
        if int(cm.pixelFormat) != _RGB888:
            raise RobotIOError(f"expected RGB888 color, got {cm.pixelFormat} from {self._source()}")
        if (dm.resolutionX, dm.resolutionY) != (cm.resolutionX, cm.resolutionY):
            raise RobotIOError(
                f"expected depth and color of one size to register them, got depth {dm.resolutionX}x{dm.resolutionY} "
                f"and color {cm.resolutionX}x{cm.resolutionY} from {self._source()}"
            )
        self._depth_unit = _DEPTH_UNITS_M[int(dm.pixelFormat)]
        self._intrinsics = self._make_intrinsics(cm.resolutionX, cm.resolutionY)
        self._fps = int(cm.fps or dm.fps or 0)
        self._ended = False
        self._last_index = {"depth": 0, "color": 0}
        self._pending = {"depth": None, "color": None}
        self.unpaired_dropped = {"depth": 0, "color": 0}
        self.frames_read = 0
        self._depth.start()
        self._color.start()
        self._streaming = True

    def _set_modes(self) -> None:
        openni2, c = self._openni2, self.config
        for name, stream, formats in (
            ("depth", self._depth, tuple(_DEPTH_UNITS_M)),
            ("color", self._color, (_RGB888,)),
        ):
            modes = stream.get_sensor_info().videoModes
            match = [
                m
                for m in modes
                if (m.resolutionX, m.resolutionY, m.fps) == (c.width, c.height, c.fps)
                and int(m.pixelFormat) in formats
            ]
            if not match:
                have = sorted(
                    {f"{m.resolutionX}x{m.resolutionY}@{m.fps} {int(m.pixelFormat)}" for m in modes}
                )
                raise RobotIOError(
                    f"{self._source()} has no {name} mode {c.width}x{c.height} @ {c.fps} fps in formats {formats}; "
                    f"it offers {have}"
                )
            cur = stream.get_video_mode()
            if (cur.resolutionX, cur.resolutionY, cur.fps) == (c.width, c.height, c.fps) and int(
                cur.pixelFormat
            ) in formats:
                continue  # already there (and some drivers, e.g. Dummy, cannot set a mode)
            match.sort(key=lambda m: formats.index(int(m.pixelFormat)))
            mode = openni2.VideoMode(
                resolutionX=c.width,
                resolutionY=c.height,
                fps=c.fps,
                pixelFormat=match[0].pixelFormat,
            )
            stream.set_video_mode(mode)

    def _make_intrinsics(self, width: int, height: int) -> Intrinsics:
        c = self.config
        if c.fx > 0 or c.fy > 0:
            if not (c.fx > 0 and c.fy > 0):
                raise RobotIOError(
                    f"expected both fx and fy > 0 to override the intrinsics, got fx={c.fx} fy={c.fy}"
                )
            return Intrinsics(width, height, c.fx, c.fy, c.cx or width / 2.0, c.cy or height / 2.0)
        fov = _fov(self._color) or _fov(self._depth)
        if fov is None:
            raise RobotIOError(
                f"{self._source()} reports no field of view, so its intrinsics are unknown; "
                "set fx and fy (and cx, cy) in the openni2 camera config"
            )
        return intrinsics_from_fov(width, height, *fov)

    def _serial(self) -> str:
        from primesense import _openni2 as c_api

        try:
            raw = self._device.get_property(
                c_api.ONI_DEVICE_PROPERTY_SERIAL_NUMBER, ctypes.c_char * 256
            )
            return _text(bytes(raw))
        except Exception:
            return ""

    def disconnect(self) -> None:
        streams = [s for s in (self._depth, self._color) if s is not None]
        # OpenNI2 2.2's file player thread sets its "running" flag when it starts: a file
        # device closed before that thread ran is never joined, gets killed, and the
        # runtime segfaults at exit (oniShutdown). A frame read, or ready, comes from that
        # thread: it has started. Only without streaming is a fixed wait left.
        player_started = bool(self.config.file and self._streaming and self.frames_read)
        if self.config.file and self._streaming and not self.frames_read and self._openni2:
            with contextlib.suppress(Exception):
                ready = self._openni2.wait_for_any_stream(streams, self.config.timeout_s)
                player_started = ready is not None
        self._streaming = False
        device, self._device = self._device, None
        self._depth = self._color = None
        for s in streams:
            with contextlib.suppress(Exception):
                s.stop()
        if streams:
            time.sleep(_STOP_SETTLE_S)
        for s in streams:
            with contextlib.suppress(Exception):
                s.close()
        if device is not None:
            if self.config.file and not player_started:
                time.sleep(max(0.0, self._opened_at + _FILE_THREAD_START_S - time.monotonic()))
            with contextlib.suppress(Exception):
                device.close()

    @property
    def is_connected(self) -> bool:
        return self._device is not None

    # -- data ---------------------------------------------------------------------------

    @property
    def intrinsics(self) -> Intrinsics:
        self._require_connected()
        assert self._intrinsics is not None
        return self._intrinsics

    @property
    def depth_unit_m(self) -> float:
        """Meters per raw depth unit (0.001 or 0.0001)."""
        self._require_connected()
        return self._depth_unit

    @property
    def live(self) -> bool:
        return not self.config.file

    _SETTINGS = ("auto_exposure", "auto_white_balance", "exposure", "gain")  # in set order

    def _camera_settings(self) -> Any:
        """The color stream's OpenNI2 CameraSettings, or None (a recording, the Dummy)."""
        self._require_connected()
        return None if self.config.file else getattr(self._color, "camera", None)

    def read_settings(self) -> dict[str, Any]:
        """The color stream's auto exposure / white balance switches, exposure and gain,
        where the device reports them ({} when it has no camera settings)."""
        cs, out = self._camera_settings(), {}
        for name in self._SETTINGS if cs is not None else ():
            with contextlib.suppress(Exception):
                out[name] = float(getattr(cs, f"get_{name}")())
        return {"color": out} if out else {}

    def apply_settings(self, settings: dict[str, Any]) -> None:
        """Set recorded settings again; RobotIOError naming each one that did not take."""
        if not settings:
            return
        wanted = dict(settings.get("color") or {})
        cs = self._camera_settings()
        if cs is None or set(settings) != {"color"}:
            raise RobotIOError(
                f"{self} has no camera settings to set; the session recorded {settings}"
            )
        problems = []
        for name in self._SETTINGS:
            if name not in wanted:
                continue
            try:
                value = wanted[name]
                getattr(cs, f"set_{name}")(bool(value) if name.startswith("auto") else int(value))
                if float(getattr(cs, f"get_{name}")()) != float(value):
                    problems.append(f"color {name}={value:g}: the device holds another value")
            except Exception as e:
                problems.append(f"color {name}={wanted[name]:g}: {e}")
        problems += [
            f"color {n}: not a setting robolabel records" for n in set(wanted) - set(self._SETTINGS)
        ]
        if problems:
            raise RobotIOError("cannot set the recorded camera settings: " + "; ".join(problems))

    def info(self) -> dict[str, str]:
        out = {"model": self._info.get("model", "OpenNI2"), "serial": self._info.get("serial", "")}
        if self.config.file:
            out["file"] = str(self.config.file)
        elif self._info.get("uri"):
            out["uri"] = self._info["uri"]
        if self.registration:
            out["registration"] = self.registration
        return out

    def _source(self) -> str:
        return (
            f"recording {self.config.file}"
            if self.config.file
            else f"device {self.config.uri or '(first found)'}"
        )

    def _end_error(self) -> RobotIOError:
        return RobotIOError(
            f"no more frames: end of recording {self.config.file} after {self.frames_read} frame(s)"
        )

    def _pair_tolerance_us(self) -> float:
        """Largest depth-to-color timestamp gap of a pair: the config's, else half a frame
        period at the streams' rate."""
        if self.config.pair_tolerance_s > 0:
            return self.config.pair_tolerance_s * 1e6
        fps = self._fps or self.config.fps or 30
        return 0.5e6 / fps

    def read(self) -> RGBDFrame:
        """The next depth + color pair, paired by timestamp (see the module docstring)."""
        self._require_connected()
        if self._ended:
            raise self._end_error()
        deadline = time.monotonic() + self.config.timeout_s
        tolerance = self._pair_tolerance_us()
        while True:
            for kind in ("depth", "color"):
                if self._pending[kind] is None:
                    self._pending[kind] = self._next(kind, deadline)
            depth, color = self._pending["depth"], self._pending["color"]
            skew = depth[2] - color[2]
            if abs(skew) <= tolerance:
                break
            older = "depth" if skew < 0 else "color"  # no partner will come for it
            self._pending[older] = None
            self.unpaired_dropped[older] += 1
        self._pending = {"depth": None, "color": None}
        if self.config.file and all(
            self._last_index[k] >= self._frames_in_file[k] for k in ("depth", "color")
        ):
            self._ended = True  # the next read() reports the end; this pair is the last
        self.frames_read += 1
        return RGBDFrame(
            color=color[0],
            depth=depth[0].astype(np.float32) * np.float32(self._depth_unit),
            intrinsics=self.intrinsics,
            timestamp=color[2] / 1e6,
            depth_timestamp=depth[2] / 1e6,
            device={"model": self._info.get("model", ""), "serial": self._info.get("serial", "")},
        )

    def _next(self, kind: str, deadline: float) -> tuple[np.ndarray, int, int]:
        """The next frame of one stream before `deadline`: (pixels, frame index, us)."""
        c, stream = self.config, {"depth": self._depth, "color": self._color}[kind]
        remaining = deadline - time.monotonic()
        ready = self._openni2.wait_for_any_stream([stream], remaining) if remaining > 0 else None
        if ready is None:
            if c.file:
                raise RobotIOError(
                    f"{self} produced no {kind} frame within {c.timeout_s} s from {c.file} "
                    "(OpenNI2's player hands out no frames for a stream recorded without a "
                    "cropping property, e.g. the Dummy device's)"
                )
            raise FrameTimeoutError(f"{self} sent no {kind} frame within {c.timeout_s} s")
        got = self._grab(kind, ready)
        if c.file:
            index = got[1]
            if index <= self._last_index[kind] or index > self._frames_in_file[kind]:
                self._ended = True  # the player wrapped around: every frame was read
                raise self._end_error()
            self._last_index[kind] = index
        return got

    def _grab(self, kind: str, stream: Any) -> tuple[np.ndarray, int, int]:
        """(pixels copied out of the frame, frame index, timestamp in us)."""
        frame = stream.read_frame()
        try:
            w, h = frame.width, frame.height
            k = self.intrinsics
            if (w, h) != (k.width, k.height):
                raise RobotIOError(
                    f"expected {kind} frames of {k.width}x{k.height}, got {w}x{h} (cropped?) from {self._source()}"
                )
            if kind == "depth":
                a = np.frombuffer(frame.get_buffer_as_uint16(), dtype=np.uint16)
                a = a[: h * frame.stride // 2].reshape(h, frame.stride // 2)[:, :w]
            else:
                a = np.frombuffer(frame.get_buffer_as_uint8(), dtype=np.uint8)
                a = a[: h * frame.stride].reshape(h, frame.stride)[:, : w * 3].reshape(h, w, 3)
            if self._unmirror[kind]:
                a = a[:, ::-1]
            return np.ascontiguousarray(a).copy(), int(frame.frameIndex), int(frame.timestamp)
        finally:
            frame.close()


def _text(b: Any) -> str:
    if isinstance(b, bytes | bytearray):
        return bytes(b).split(b"\0", 1)[0].decode(errors="replace")
    return str(b or "")
