"""Fault injection for the simulator: a camera and an arm that fail on purpose.

    spec = FaultSpec.parse("drop=0.05,stall=0.02,blur=0.02,disconnect@40,estop@80")
    camera, arm = FaultyCamera(SimCamera(...), spec, seed), FaultyArm(SimArm(...), spec)

The spec is a comma-separated list. `KIND=P` injects a frame fault into each camera read
with probability P; `KIND@K` injects one at capture K of the session (1-based, the first
read of that capture); `shift@R=M` slides the workcell M meters (along the workcell's x
axis) from object round R on. Frame faults (each a way a real camera fails):

    drop      the read times out (FrameTimeoutError): a dropped frame
    stall     the previous frame again, same timestamp: a camera that stopped streaming
    blur      the color image smeared along a 15 px line: taken while the arm still swings
    black     an all-black color image: the exposure or the color stream failed
    nodepth   no valid depth pixel: the projector or the depth stream failed

Device faults, at a capture only: `disconnect@K` (the read raises ConnectionLostError and
the camera stays gone until reconnected; the first reconnect attempt fails too) and
`estop@K` (move_to raises ProtectiveStopError; the arm stays stopped until
clear_protective_stop(), what a person does on the pendant). Session faults (`enospc`,
`kill`, `pause`) are parsed here and carried out by the collector (collector/inject.py).
The wrappers call `on_fault(kind, detail)` before each fault takes effect, so the record
of what was injected survives even a kill.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from robot_io.devices import Arm, Camera
from robot_io.errors import (
    ConnectionLostError,
    FrameTimeoutError,
    ProtectiveStopError,
    RobotIOError,
)
from robot_io.poses import invert, make_pose
from robot_io.types import RGBDFrame

FRAME_FAULTS = ("drop", "stall", "blur", "black", "nodepth")
DEVICE_FAULTS = ("disconnect", "estop")
SESSION_FAULTS = ("enospc", "kill", "pause")
BLUR_PX = 15


@dataclass
class FaultSpec:
    """rates: frame fault -> probability per read; at: fault -> capture numbers (1-based);
    shifts: (object round, meters) workcell slides."""

    rates: dict[str, float] = field(default_factory=dict)
    at: dict[str, set[int]] = field(default_factory=dict)
    shifts: list[tuple[int, float]] = field(default_factory=list)

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        spec = cls()
        for item in (t.strip() for t in (text or "").split(",")):
            if item:
                spec._add(item)
        if sum(spec.rates.values()) > 1.0:
            raise RobotIOError(
                f"fault rates add up to {sum(spec.rates.values()):.2f} > 1 in {text!r}"
            )
        return spec

    def _add(self, item: str) -> None:
        known = ", ".join(FRAME_FAULTS + DEVICE_FAULTS + SESSION_FAULTS)
        hint = f"expected KIND=RATE, KIND@CAPTURE or shift@ROUND=METERS (kinds: {known})"
        try:
            if item.startswith("shift@"):
                at, _, meters = item[len("shift@") :].partition("=")
                self.shifts.append((int(at), float(meters or 0.01)))
                return
            if "@" in item:
                kind, _, at = item.partition("@")
                if kind not in FRAME_FAULTS + DEVICE_FAULTS + SESSION_FAULTS:
                    raise ValueError(f"unknown fault {kind!r}")
                k = int(at)
                if k < 1:
                    raise ValueError("captures count from 1")
                self.at.setdefault(kind, set()).add(k)
                return
            kind, _, rate = item.partition("=")
            if kind not in FRAME_FAULTS:
                raise ValueError(f"{kind!r} has no rate (rates: {', '.join(FRAME_FAULTS)})")
            p = float(rate)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"rate {p} outside 0..1")
            self.rates[kind] = p
        except ValueError as e:
            raise RobotIOError(f"bad --inject item {item!r}: {e}; {hint}") from None

    def to_text(self) -> str:
        parts = [f"{k}={p:g}" for k, p in self.rates.items()]
        parts += [f"{k}@{n}" for k, ns in self.at.items() for n in sorted(ns)]
        parts += [f"shift@{r}={m:g}" for r, m in self.shifts]
        return ",".join(parts)

    def shift_at(self, round_index: int) -> float:
        """Meters the workcell has slid by object round `round_index` (summed slides)."""
        return sum(m for r, m in self.shifts if r <= round_index)


def workcell_slide(T_world_workcell: np.ndarray, meters: float) -> np.ndarray:
    """(4, 4) world displacement that slides a workcell `meters` along its own x axis."""
    Twc = np.asarray(T_world_workcell, dtype=np.float64)
    return Twc @ make_pose(t=[meters, 0.0, 0.0]) @ invert(Twc)


def motion_blur(color: np.ndarray, px: int = BLUR_PX) -> np.ndarray:
    """(H, W, 3) uint8 smeared along a horizontal line of `px` pixels."""
    kernel = np.full((1, px), 1.0 / px, np.float32)
    return cv2.filter2D(color, -1, kernel, borderType=cv2.BORDER_REFLECT)


OnFault = Callable[[str, dict[str, Any]], None]


class FaultyCamera(Camera):
    """A camera that injects the spec's frame faults and disconnects (see the module)."""

    def __init__(self, camera: Camera, spec: FaultSpec, seed: int = 0, on_fault: OnFault = None):
        self.inner = camera
        self.spec = spec
        self.seed = seed
        self.on_fault = on_fault or (lambda kind, detail: None)
        self.Config = type(camera).Config
        self.capture = 0
        self.read_in_capture = 0
        self._pending: set[str] = set()  # positional faults of this capture not yet fired
        self._gone = False
        self._failing_connects = 0
        self._last: RGBDFrame | None = None
        self.injected: dict[str, int] = {}

    def __repr__(self) -> str:
        return f"FaultyCamera({self.inner!r}, {self.spec.to_text()!r})"

    def capture_started(self, capture: int, positional: set[str]) -> None:
        """Capture number `capture` begins; `positional` are its KIND@K faults to fire."""
        self.capture = capture
        self.read_in_capture = 0
        self._pending = set(positional)

    # -- Device ------------------------------------------------------------------------

    def connect(self) -> None:
        if self._failing_connects > 0:
            self._failing_connects -= 1
            raise ConnectionLostError(f"{self.inner!r}: no such device (injected disconnect)")
        self._gone = False
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    @property
    def is_connected(self) -> bool:
        return self.inner.is_connected and not self._gone

    # -- Camera ------------------------------------------------------------------------

    @property
    def intrinsics(self):
        return self.inner.intrinsics

    @property
    def world(self) -> Any:
        return getattr(self.inner, "world", None)

    def info(self) -> dict[str, str]:
        return self.inner.info()

    @property
    def live(self) -> bool:
        return self.inner.live

    def follow(self, arm: Arm, T_tool_camera: np.ndarray) -> None:
        self.inner.follow(arm, T_tool_camera)

    def read_settings(self) -> dict[str, Any]:
        return self.inner.read_settings()

    def apply_settings(self, settings: dict[str, Any]) -> None:
        self.inner.apply_settings(settings)

    def _fire(self, kind: str, **detail: Any) -> None:
        self.injected[kind] = self.injected.get(kind, 0) + 1
        self.on_fault(kind, {"capture": self.capture, "read": self.read_in_capture, **detail})

    def _draw(self) -> str | None:
        """The frame fault of this read, if any: the capture's positional one on its first
        read, else one drawn from the rates (seeded by capture and read)."""
        if self.read_in_capture == 1:
            for kind in FRAME_FAULTS:
                if kind in self._pending:
                    self._pending.discard(kind)
                    return kind
        if not self.spec.rates:
            return None
        u = np.random.default_rng([self.seed, 0xFA17, self.capture, self.read_in_capture]).random()
        for kind, p in self.spec.rates.items():
            if u < p:
                return kind
            u -= p
        return None

    def read(self) -> RGBDFrame:
        if self._gone:
            raise ConnectionLostError(f"{self.inner!r} is disconnected (injected)")
        self._require_connected()
        self.read_in_capture += 1
        if "disconnect" in self._pending:
            self._pending.discard("disconnect")
            self._fire("disconnect")
            self._gone, self._failing_connects = True, 1
            raise ConnectionLostError(f"{self.inner!r}: the camera disconnected (injected)")
        kind = self._draw()
        if kind == "drop":
            self._fire(kind)
            raise FrameTimeoutError(f"{self.inner!r} sent no frame in time (injected drop)")
        if kind == "stall" and self._last is not None:
            self._fire(kind, timestamp=self._last.timestamp)
            return replace(self._last, color=self._last.color.copy(), depth=self._last.depth.copy())
        frame = self.inner.read()
        self._last = frame
        if kind in ("blur", "black", "nodepth"):
            self._fire(kind, timestamp=frame.timestamp)
        if kind == "blur":
            return replace(frame, color=motion_blur(frame.color))
        if kind == "black":
            return replace(frame, color=np.zeros_like(frame.color))
        if kind == "nodepth":
            return replace(frame, depth=np.zeros_like(frame.depth))
        return frame


class FaultyArm(Arm):
    """An arm that protective-stops at the spec's `estop@K` captures (see the module)."""

    def __init__(self, arm: Arm, on_fault: OnFault = None):
        self.inner = arm
        self.on_fault = on_fault or (lambda kind, detail: None)
        self.Config = type(arm).Config
        self.workspace = arm.workspace
        self.capture = 0
        self._pending: set[str] = set()
        self.stopped = False

    def __repr__(self) -> str:
        return f"FaultyArm({self.inner!r})"

    def capture_started(self, capture: int, positional: set[str]) -> None:
        self.capture = capture
        self._pending = set(positional)

    def clear_protective_stop(self) -> None:
        """What a person does on the pendant once the cause is gone."""
        self.stopped = False

    def connect(self) -> None:
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    @property
    def is_connected(self) -> bool:
        return self.inner.is_connected

    @property
    def settle_s(self) -> float:
        return self.inner.settle_s

    def move_to(self, T_world_tool: np.ndarray) -> float:
        if "estop" in self._pending:
            self._pending.discard("estop")
            self.on_fault("estop", {"capture": self.capture})
            self.stopped = True
        if self.stopped:
            raise ProtectiveStopError(
                f"{self.inner!r} is in a protective stop (injected); clear it, then resume"
            )
        return self.inner.move_to(T_world_tool)

    def tool_pose(self) -> np.ndarray:
        return self.inner.tool_pose()

    def true_tool_pose(self) -> np.ndarray:
        true_pose = getattr(self.inner, "true_tool_pose", None)
        return true_pose() if callable(true_pose) else self.inner.tool_pose()

    def joints(self) -> np.ndarray:
        return self.inner.joints()

    def check_reachable(self, T_world_tool: np.ndarray, what: str = "target") -> None:
        self.inner.check_reachable(T_world_tool, what)

    def tool_speed(self) -> float | None:
        return self.inner.tool_speed()
