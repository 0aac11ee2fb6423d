"""Arm and Camera interfaces, the workspace box, and the one factory for both.

A backend is a class with a `Config` dataclass, registered below under a type name
("sim", "ur", "realsense", "openni2"). The factory imports the backend module only when
that type is built, and backends import their vendor SDK only in `connect()`, so the rest
of robolabel works where an SDK is not installed. Drivers never print or prompt.
"""

from __future__ import annotations

import dataclasses
import importlib
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from robot_io.errors import OutsideWorkspaceError, RobotIOError, UnknownBackendError
from robot_io.types import Intrinsics, RGBDFrame

ARM_BACKENDS: dict[str, str] = {
    "sim": "robot_io.sim.arm:SimArm",
    "ur": "robot_io.backends.ur:URArm",
}
CAMERA_BACKENDS: dict[str, str] = {
    "sim": "robot_io.sim.camera:SimCamera",
    "realsense": "robot_io.backends.realsense:RealSenseCamera",
    "openni2": "robot_io.backends.openni2:OpenNI2Camera",
}


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box in world coordinates (meters) that the tool center must stay in."""

    min_xyz: tuple[float, float, float] = (-0.60, -0.10, -0.20)
    max_xyz: tuple[float, float, float] = (0.60, 0.80, 0.90)

    def contains(self, T_world_tool: np.ndarray) -> bool:
        p = np.asarray(T_world_tool)[:3, 3]
        return bool(np.all(p >= self.min_xyz) and np.all(p <= self.max_xyz))

    def check(self, T_world_tool: np.ndarray, what: str = "target") -> None:
        """Raise OutsideWorkspaceError naming the target when the tool would leave the box."""
        if not self.contains(T_world_tool):
            p = np.round(np.asarray(T_world_tool)[:3, 3], 4).tolist()
            raise OutsideWorkspaceError(
                f"{what} tool position {p} m is outside the workspace box "
                f"min={list(self.min_xyz)} max={list(self.max_xyz)}; nothing was sent"
            )


class Device(ABC):
    """connect()/disconnect() with context-manager support. connect() cleans up on failure."""

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def disconnect(self) -> None: ...

    @property
    @abstractmethod
    def is_connected(self) -> bool: ...

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    def _require_connected(self) -> None:
        if not self.is_connected:
            raise RobotIOError(f"{type(self).__name__} is not connected; call connect() first")


class Arm(Device):
    """A 6-DoF arm that moves its tool to poses in the world (robot base) frame."""

    Config: ClassVar[type]
    workspace: WorkspaceBox

    @abstractmethod
    def move_to(self, T_world_tool: np.ndarray) -> float:
        """Move the tool linearly to a (4, 4) pose; return the motion time in seconds."""

    @abstractmethod
    def tool_pose(self) -> np.ndarray:
        """(4, 4) T_world_tool as the arm reports it."""

    @abstractmethod
    def joints(self) -> np.ndarray:
        """(6,) joint angles in radians as the arm reports them."""

    @abstractmethod
    def check_reachable(self, T_world_tool: np.ndarray, what: str = "target") -> None:
        """Raise OutsideWorkspaceError / UnreachableTargetError without moving."""

    @property
    def settle_s(self) -> float:
        """Seconds the arm needs to come to rest after move_to returns (a frame taken
        sooner may be blurred); the collector waits this long before a capture."""
        return 0.0

    def tool_speed(self) -> float | None:
        """Linear tool speed in m/s as the arm reports it, or None when it reports none
        (the collector then only waits its settle time before a capture)."""
        return None


class Camera(Device):
    """An RGB-D camera whose depth is registered to its color image."""

    Config: ClassVar[type]

    @property
    @abstractmethod
    def intrinsics(self) -> Intrinsics: ...

    @abstractmethod
    def read(self) -> RGBDFrame:
        """One registered frame; T_world_camera is left to the caller unless the camera knows it."""

    def info(self) -> dict[str, str]:
        """Model and serial for the session record."""
        return {"model": type(self).__name__, "serial": ""}

    @property
    def live(self) -> bool:
        """Whether frames are taken now, their timestamps running with real time (False
        for a recording played back: its timestamps are the recording's)."""
        return True

    def read_settings(self) -> dict[str, Any]:
        """The image settings in force (exposure, gain, white balance, laser power, depth
        preset, ...) as JSON-able values, for session.json; {} when the camera has none."""
        return {}

    def apply_settings(self, settings: dict[str, Any]) -> None:
        """Set the recorded `settings` again (a resumed session must see what the first run
        saw); RobotIOError naming each setting the device cannot take. This default
        accepts only an empty record."""
        if settings:
            raise RobotIOError(
                f"{type(self).__name__} cannot set camera settings; the session recorded "
                f"{sorted(settings)}"
            )

    def follow(self, arm: Arm, T_tool_camera: np.ndarray) -> None:  # noqa: B027
        """Hook for cameras that need the arm's pose (the simulator renders from it)."""


def _load(table: dict[str, str], kind: str, type_name: str) -> type:
    if type_name not in table:
        raise UnknownBackendError(
            f"unknown {kind} type {type_name!r}; known: {', '.join(sorted(table))}"
        )
    module, _, cls = table[type_name].partition(":")
    return getattr(importlib.import_module(module), cls)


def _config(cls: type, options: dict[str, Any] | None) -> Any:
    options = dict(options or {})
    known = {f.name for f in dataclasses.fields(cls.Config)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise RobotIOError(
            f"unknown option(s) {unknown} for {cls.__name__}; known: {', '.join(sorted(known))}"
        )
    # Nested dataclass options (e.g. workspace = {min_xyz = [...], max_xyz = [...]} in TOML)
    # arrive as dicts; build them into their dataclass.
    for f in dataclasses.fields(cls.Config):
        value = options.get(f.name)
        if isinstance(value, dict) and f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
            if dataclasses.is_dataclass(default):
                options[f.name] = type(default)(**value)
    try:
        return cls.Config(**options)
    except TypeError as e:
        raise RobotIOError(f"bad option for {cls.__name__}: {e}") from None


def make_arm(type_name: str, options: dict[str, Any] | None = None) -> Arm:
    """Build (not connect) an arm backend by type name, e.g. make_arm("ur", {"host": ...})."""
    cls = _load(ARM_BACKENDS, "robot", type_name)
    return cls(_config(cls, options))


def make_camera(type_name: str, options: dict[str, Any] | None = None) -> Camera:
    """Build (not connect) a camera backend by type name."""
    cls = _load(CAMERA_BACKENDS, "camera", type_name)
    return cls(_config(cls, options))


def backend_config(kind: str, type_name: str) -> Any:
    """The default Config of a backend, for `robolabel config show`."""
    table = ARM_BACKENDS if kind == "robot" else CAMERA_BACKENDS
    return _load(table, kind, type_name).Config()
