"""What the collector does when a device fails mid-session, instead of ending the session.

- camera frame timeout: read again once; camera disconnect (or a second timeout):
  reconnect with retries (robot_io.reconnect), set the recorded camera settings again,
  follow the arm again, read again: the session resumes in place. Still gone after the
  retries: RobotIOError with the resume command.
- protective stop: the operator is asked to clear it and choose retry or stop.
Every fault is journaled as a "fault" event with what was done about it. A full disk is
not handled here: DiskFullError stops the run (nothing can be journaled without space).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from collector.operator import RETRY, Operator
from datasets.errors import SessionError
from datasets.session import Session
from robot_io.devices import Arm, Camera
from robot_io.errors import ConnectionLostError, FrameTimeoutError, ProtectiveStopError
from robot_io.reconnect import reconnect
from robot_io.types import RGBDFrame


class CollectionStopped(SessionError):
    """The operator chose to stop; every journaled capture is whole, resume continues."""


@dataclass
class FaultConfig:
    """reconnect_attempts: connects tried after a camera dropped out; reconnect_backoff_s:
    wait after the first failed one, doubled after each (at most 8 s)."""

    reconnect_attempts: int = 5
    reconnect_backoff_s: float = 0.5

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FaultConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SessionError(f"unknown [collect.faults] key(s) {unknown}; known: {sorted(known)}")
        return cls(**d)


class Recovery:
    """Reads frames and moves the arm, riding out camera dropouts and protective stops."""

    def __init__(
        self,
        session: Session,
        arm: Arm,
        camera: Camera,
        operator: Operator,
        T_tool_camera: np.ndarray,
        config: FaultConfig,
        on_reconnect: Callable[[], None] = lambda: None,
    ):
        self.session = session
        self.arm = arm
        self.camera = camera
        self.operator = operator
        self.T_tool_camera = T_tool_camera
        self.config = config
        self.on_reconnect = on_reconnect
        self.where = ""

    def read(self) -> RGBDFrame:
        """One frame; a timeout is read again once, a dropout reconnected (see module)."""
        try:
            return self.camera.read()
        except FrameTimeoutError as e:
            self.session.append_event("fault", fault="frame_timeout", at=self.where,
                                      detail=str(e), action="read again")  # fmt: skip
            try:
                return self.camera.read()
            except ConnectionLostError as again:
                return self._reconnect_and_read(again)
        except ConnectionLostError as e:
            return self._reconnect_and_read(e)

    def _reconnect_and_read(self, error: ConnectionLostError) -> RGBDFrame:
        c = self.config
        try:
            attempts = reconnect(self.camera, c.reconnect_attempts, c.reconnect_backoff_s)
        except ConnectionLostError as e:
            self.session.append_event("fault", fault="camera_lost", at=self.where,
                                      detail=str(e), action="stopped")  # fmt: skip
            raise ConnectionLostError(
                f"{self.where}: the camera dropped out ({error}) and did not come back: {e}. "
                f"Captures so far are saved; continue with `robolabel collect --resume "
                f"{self.session.path}`"
            ) from e
        settings = self.session.meta.get("camera", {}).get("settings") or {}
        self.camera.apply_settings(settings)
        self.camera.follow(self.arm, self.T_tool_camera)
        self.on_reconnect()
        self.session.append_event("fault", fault="camera_reconnected", at=self.where,
                                  detail=str(error), attempts=attempts,
                                  action="reconnected, settings set again, capture repeated")  # fmt: skip
        return self.camera.read()

    def move(self, target: np.ndarray) -> float:
        """move_to; a protective stop asks the operator (retry once cleared, or stop)."""
        while True:
            try:
                return self.arm.move_to(target)
            except ProtectiveStopError as e:
                problem = f"{self.where}: the arm stopped itself ({e})"
                answer = self.operator.protective_stop(problem, self.arm)
                self.session.append_event("fault", fault="protective_stop", at=self.where,
                                          detail=str(e), action=answer)  # fmt: skip
                if answer != RETRY:
                    raise CollectionStopped(
                        f"{problem}; stopped by the operator. Captures so far are saved; "
                        f"continue with `robolabel collect --resume {self.session.path}`"
                    ) from e
