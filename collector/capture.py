"""One capture of one view: move, settle, read, check, re-capture until the frame is good.

    move to the view (Recovery.move: a protective stop asks the operator)
    wait the settle time, then for the arm's reported speed to drop below the bound
    read a frame (Recovery.read: timeouts and dropouts ridden out) and check it (checks.py)
    a failed check: move to the view again (length 0: the arm may still have been
    swinging), settle, read again, up to `recaptures` times, each reason kept; still failing:
    the operator chooses skip view (journaled "skip"), retry (move again, read again) or stop
    a good frame: its files, then its journal line with the figures of every check and the
    reasons of every re-capture

A frame of an object round (or a background re-capture) is compared with its view's
background frame (decoded once per view); the background pass's own frames with the
sharpness figures of the background frames before them, read back from their journal lines.
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from collections.abc import Iterator
from typing import Any

import numpy as np

from collector.checks import CheckConfig, CheckResult, FrameClock, check_frame, sharpness
from collector.faults import CollectionStopped, Recovery
from collector.operator import RETRY, SKIP, STOP, Operator
from datasets.session import BACKGROUND, Capture, Session
from robot_io.devices import Arm
from robot_io.poses import invert
from robot_io.types import RGBDFrame


class CaptureLoop:
    """Takes the captures of a session, one view at a time (see the module docstring)."""

    def __init__(
        self,
        session: Session,
        arm: Arm,
        recovery: Recovery,
        operator: Operator,
        checks: CheckConfig,
        injector: Any = None,
        interrupted: Any = None,
    ):
        self.session = session
        self.arm = arm
        self.recovery = recovery
        self.operator = operator
        self.checks = checks
        self.injector = injector
        self.interrupted = interrupted or (lambda: False)
        self.clock = FrameClock()
        recovery.on_reconnect = self._after_reconnect
        self.previous_timestamp: float | None = None
        self.seen_timestamps: deque[float] = deque(maxlen=256)
        self._background_sharpness: dict[int, float] = {}
        self._background_color: dict[int, np.ndarray] = {}
        self.robot_s = 0.0  # the last capture's motion time and the time from then to its line
        self.capture_s = 0.0

    def _after_reconnect(self) -> None:
        """A reconnected camera may have restarted its clock: no more "newer than the
        previous frame", but a frame seen before is still caught (seen_timestamps)."""
        self.clock.reset()
        self.previous_timestamp = None

    @property
    def settle_s(self) -> float:
        return float(max(self.checks.settle_s, self.arm.settle_s))

    # ---- references ----------------------------------------------------------------------

    def reference_sharpness(self, pass_name: str, view: int) -> float | np.ndarray | None:
        """What to compare a frame of (pass, view) with: the view's background color frame;
        in the background pass itself, the median sharpness of the views taken so far; None
        for the first one (it is compared with a second read instead)."""
        if pass_name != BACKGROUND and self.session.has(BACKGROUND, view):
            if view not in self._background_color:
                cap = self.session.background(view)
                self._background_color[view] = self.session.read_frame(cap).color
            return self._background_color[view]
        taken = [self._background(c.view) for c in self.session.captures(BACKGROUND)]
        return float(np.median(taken)) if taken else None

    def _background(self, view: int) -> float:
        if view not in self._background_sharpness:
            cap = self.session.background(view)
            value = cap.extra.get("checks", {}).get("sharpness")
            if value is None:  # a session collected before the checks existed
                value = sharpness(self.session.read_frame(cap).color)
            self._background_sharpness[view] = float(value)
        return self._background_sharpness[view]

    # ---- one capture ---------------------------------------------------------------------

    def take(
        self, pass_name: str, view: int, T_world_camera: np.ndarray, T_tool_camera: np.ndarray
    ) -> Capture | None:
        """Capture (pass, view) until a frame passes its checks; None if the operator
        skipped the view. Raises CollectionStopped when the operator stops."""
        where = f"{pass_name} view-{view:02d}"
        number = len(self.session.captures()) + 1
        self.recovery.where = where
        if self.injector is not None:
            self.injector.begin_capture(number, pass_name, view)
        target = T_world_camera @ invert(T_tool_camera)
        reference = self.reference_sharpness(pass_name, view)
        recaptured: list[dict[str, Any]] = []
        while True:
            t0 = time.perf_counter()
            self.robot_s = self.recovery.move(target) or (time.perf_counter() - t0)
            t1 = time.perf_counter()
            for attempt in range(self.checks.recaptures + 1):
                if attempt:  # the arm may have been swinging: move to the view again (a
                    self.recovery.move(target)  # move of length 0) and settle again
                not_before = time.time() + self.settle_s
                frame, result, T_world_tool = self._read_and_check(not_before, reference)
                if result.ok:
                    capture = self._write(pass_name, view, number, frame, T_world_tool,
                                          T_tool_camera, result, recaptured)  # fmt: skip
                    self.capture_s = time.perf_counter() - t1
                    return capture
                recaptured.append({"reason": result.reason, "checks": result.figures})
            last = recaptured[-1]["reason"]
            problem = f"{where} failed its capture checks {len(recaptured)} times (last: {last})"
            choice = self.checks.on_failure
            if choice == "ask":
                choice = self.operator.choose(problem, (SKIP, RETRY, STOP))
            if choice == SKIP:
                self.session.append_event(
                    "skip", **{"pass": pass_name}, view=view, capture=number, reason=last,
                    recaptured=recaptured,
                )  # fmt: skip
                return None
            if choice == STOP:
                raise CollectionStopped(
                    f"{problem}; stopped by the operator. Captures so far are saved; "
                    f"continue with `robolabel collect --resume {self.session.path}`"
                )

    def _wait_until_still(self, not_before: float) -> float | None:
        """Sleep until `not_before` (host clock), then until the arm reports a speed below
        the bound (at most settle_timeout_s); returns the last speed (None: not reported)."""
        delay = not_before - time.time()
        if delay > 0:
            time.sleep(delay)
        speed = self.arm.tool_speed()
        deadline = time.monotonic() + self.checks.settle_timeout_s
        while speed is not None and speed > self.checks.max_tool_speed:
            if time.monotonic() > deadline:
                break
            time.sleep(0.01)
            speed = self.arm.tool_speed()
        return speed

    def _read_and_check(
        self, not_before: float, reference: float | np.ndarray | None
    ) -> tuple[RGBDFrame, CheckResult, np.ndarray]:
        other_views = isinstance(reference, float)  # the median of other views' sharpness
        speed = self._wait_until_still(not_before)
        frame = self.recovery.read()
        self.clock.observe(frame.timestamp, time.time())
        T_world_tool = self.arm.tool_pose()
        newest = frame.timestamp
        if reference is None:  # the session's very first frame: a second read is the reference
            second = self.recovery.read()
            reference = max(sharpness(second.color), 1e-9)
            newest = max(newest, second.timestamp)
        live = self.recovery.camera.live
        result = check_frame(
            frame,
            self.checks,
            captured_at=self.clock.host_time(frame.timestamp) if live else None,
            not_before=not_before,
            previous_timestamp=self.previous_timestamp,
            reference_sharpness=reference,
            tool_speed=speed,
            seen_timestamps=self.seen_timestamps,
        )
        if (
            other_views
            and result.failures
            and all(f.startswith("blurred") for f in result.failures)
        ):  # other views' median: the view's own content, or blur? a second read tells
            second = self.recovery.read()
            steady = sharpness(frame.color) / max(sharpness(second.color), 1e-9)
            result.figures["sharpness_second_read"] = round(steady, 3)
            newest = max(newest, second.timestamp)
            if steady >= self.checks.min_steady_ratio:
                result.failures.clear()
        self.seen_timestamps.extend({frame.timestamp, newest})
        if self.previous_timestamp is None or newest > self.previous_timestamp:
            self.previous_timestamp = newest
        return frame, result, T_world_tool

    def _write(
        self,
        pass_name: str,
        view: int,
        number: int,
        frame: RGBDFrame,
        T_world_tool: np.ndarray,
        T_tool_camera: np.ndarray,
        result: CheckResult,
        recaptured: list[dict[str, Any]],
    ) -> Capture:
        frame.T_world_camera = T_world_tool @ T_tool_camera
        extra = {
            "capture": number,
            "settle_s": self.settle_s,
            "checks": result.figures,
            "recaptured": recaptured,
        }
        with self._writing():
            return self.session.write_capture(
                pass_name, view, frame, T_world_tool, extra=extra,
                before_journal=self._before_journal,
            )  # fmt: skip

    @contextlib.contextmanager
    def _writing(self) -> Iterator[None]:
        if self.injector is None:
            yield
            return
        with self.injector.writing():
            yield

    def _before_journal(self) -> None:
        if self.injector is not None:
            self.injector.before_journal(self.interrupted)
