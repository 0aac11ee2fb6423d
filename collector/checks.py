"""Capture checks: is this frame fit to be journaled? Figures for every frame, reasons for a bad one.

Each frame is checked before its journal line is written; every figure goes into the line
(`checks`), so a reviewer sees why a frame passed as well as why another did not:

- valid_depth: share of pixels with a depth return (a camera whose projector or depth
  stream died returns none);
- dark / saturated: share of pixels with luma <= 8, and with a channel at 254 or more
  (an all-black frame, a blown exposure);
- sharpness: mean squared Laplacian of the gray image, compared with a reference of the
  same scene: the view's background frame, over the pixels that look as they do there
  (the placed object adds detail of its own, so it is left out); for the background pass
  itself the median of the views taken so far, for the session's first frame a second
  read: a frame taken while the arm still swings is blurred and loses its fine detail.
  Views differ in how much detail they hold (a low view of a plain wall, a top view over a
  cluttered bench), so a background frame below the other views' median is kept when a
  second read of its own view is no sharper (`sharpness_second_read`): a still camera;
- fresh: the frame's capture time (its timestamp mapped to the host clock, `FrameClock`;
  live cameras only) is after the end of the motion plus the settle time, and the frame is
  newer than the previous one (a camera that stopped streaming hands out the same frame,
  same timestamp, again);
- pair_skew_s: color and depth timestamps of the pair, when the camera stamps both;
- tool_speed: the arm's reported speed when the frame was taken (the collector waits for
  it to drop below the bound first).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from datasets.errors import SessionError
from robot_io.types import RGBDFrame

ON_FAILURE = ("ask", "skip", "retry", "stop")


@dataclass
class CheckConfig:
    """Bounds of the capture checks and what to do when a frame keeps failing them.

    settle_s: wait after the end of a motion before a frame may be taken (s; the arm's own
    `Arm.settle_s` when that is longer). max_tool_speed: the arm's reported speed must
    be below this (m/s) before the frame is read; settle_timeout_s: how long to wait for it.
    min_valid_depth: least share of pixels with depth. max_dark / max_saturated: largest
    share of near-black / saturated pixels. min_sharpness_ratio: least sharpness relative
    to the reference frame of the same scene. min_steady_ratio: where the reference is
    other views (the background pass), a frame below it is still kept when a second read
    of the same view is at most this much sharper (the camera is still: the view itself
    has less fine detail than the others). max_pair_skew_s: largest color-to-depth
    timestamp gap. recaptures: re-captures after a failed check (each reason journaled);
    then on_failure: "ask" the operator (skip view, retry, stop; the simulated operator
    skips), or always "skip", "retry" or "stop".
    """

    settle_s: float = 0.0
    max_tool_speed: float = 0.005
    settle_timeout_s: float = 5.0
    min_valid_depth: float = 0.3
    max_dark: float = 0.5
    max_saturated: float = 0.3
    min_sharpness_ratio: float = 0.6
    min_steady_ratio: float = 0.85
    max_pair_skew_s: float = 0.02
    recaptures: int = 3
    on_failure: str = "ask"

    def __post_init__(self) -> None:
        if self.on_failure not in ON_FAILURE:
            raise SessionError(
                f"expected checks.on_failure in {ON_FAILURE}, got {self.on_failure!r}"
            )
        if self.recaptures < 0:
            raise SessionError(f"expected checks.recaptures >= 0, got {self.recaptures}")
        for name in ("min_valid_depth", "max_dark", "max_saturated"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise SessionError(f"expected 0 <= checks.{name} <= 1, got {getattr(self, name)}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CheckConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SessionError(f"unknown [collect.checks] key(s) {unknown}; known: {sorted(known)}")
        return cls(**d)


class FrameClock:
    """Maps a camera's frame timestamps onto the host clock (time.time()).

    A camera stamps frames on its own clock; the host sees each frame some latency later.
    The smallest (host time at read - frame timestamp) seen so far is the clock offset
    plus the shortest latency, so timestamp + offset is the frame's capture time on the
    host clock, to within that latency (exact for the simulator, which stamps host time).
    """

    def __init__(self) -> None:
        self.offset: float | None = None

    def observe(self, timestamp: float, host_time: float) -> None:
        delta = host_time - timestamp
        self.offset = delta if self.offset is None else min(self.offset, delta)

    def host_time(self, timestamp: float) -> float:
        return timestamp + (self.offset or 0.0)

    def reset(self) -> None:
        """After a reconnect the camera's clock may have restarted."""
        self.offset = None


def _gray(color: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(color, cv2.COLOR_RGB2GRAY).astype(np.float32)


def _detail(gray: np.ndarray) -> np.ndarray:
    lap = cv2.Laplacian(gray, cv2.CV_32F, ksize=1)
    return lap * lap


def sharpness(color: np.ndarray) -> float:
    """Mean squared Laplacian of the gray image ((H, W, 3) uint8 RGB): fine detail."""
    return float(np.mean(_detail(_gray(color))))


MIN_UNCHANGED_SHARE = 0.2  # below this, the whole frame is compared instead


def sharpness_against(color: np.ndarray, background: np.ndarray) -> tuple[float, float]:
    """(sharpness ratio, share of pixels compared) of a frame against its view's background
    frame, both (H, W, 3) uint8 RGB: the fine detail of the two over the pixels where the
    frame (brought to the background's mean brightness) looks like the background, at
    least 3 px away from any change; the whole frame when too little is unchanged."""
    f, b = _gray(color), _gray(background)
    f *= float(b.mean()) / max(float(f.mean()), 1e-6)
    smooth_f, smooth_b = cv2.GaussianBlur(f, (0, 0), 3.0), cv2.GaussianBlur(b, (0, 0), 3.0)
    same = (np.abs(smooth_f - smooth_b) < 6.0).astype(np.uint8)
    same = cv2.erode(same, np.ones((7, 7), np.uint8)) > 0
    share = float(same.mean())
    df, db = _detail(f), _detail(b)
    if share < MIN_UNCHANGED_SHARE:
        return float(df.mean() / max(float(db.mean()), 1e-9)), 1.0
    return float(df[same].mean() / max(float(db[same].mean()), 1e-9)), share


@dataclass
class CheckResult:
    """The figures of one frame and the failed checks' reasons (empty = good)."""

    figures: dict[str, Any] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def reason(self) -> str:
        return "; ".join(self.failures)


def check_frame(
    frame: RGBDFrame,
    config: CheckConfig,
    *,
    captured_at: float | None,
    not_before: float,
    previous_timestamp: float | None,
    reference_sharpness: float | np.ndarray | None,
    tool_speed: float | None,
    seen_timestamps: Collection[float] = (),
) -> CheckResult:
    """Check one frame.

    captured_at: its capture time on the host clock (FrameClock; None for a recording,
    whose timestamps are not the host's time); not_before: end of the motion + settle time
    (host clock); previous_timestamp: the camera's last frame before this one (None at the
    start, and after a reconnect, when the camera's clock may have restarted);
    seen_timestamps: of frames delivered before (a frame delivered again is stale even
    across a reconnect); reference_sharpness: the view's background color frame ((H, W, 3)
    uint8, compared where unchanged), or the sharpness of a frame of the same scene, or
    None (no reference yet);
    tool_speed: m/s when it was read (None: unknown)."""
    r = CheckResult()
    f, c = r.figures, config
    f["timestamp"] = float(frame.timestamp)
    f["valid_depth"] = round(float(np.count_nonzero(frame.depth > 0)) / frame.depth.size, 4)
    if f["valid_depth"] < c.min_valid_depth:
        r.failures.append(
            f"valid depth {f['valid_depth']:.0%} < {c.min_valid_depth:.0%} (no depth stream?)"
        )
    gray = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
    f["dark"] = round(float(np.count_nonzero(gray <= 8)) / gray.size, 4)
    f["saturated"] = round(float(np.count_nonzero(frame.color.max(axis=2) >= 254)) / gray.size, 4)
    if f["dark"] > c.max_dark:
        r.failures.append(f"under-exposed: {f['dark']:.0%} of pixels black > {c.max_dark:.0%}")
    if f["saturated"] > c.max_saturated:
        r.failures.append(
            f"over-exposed: {f['saturated']:.0%} of pixels saturated > {c.max_saturated:.0%}"
        )
    f["sharpness"] = round(sharpness(frame.color), 3)
    ratio = None
    if isinstance(reference_sharpness, np.ndarray):
        ratio, f["sharpness_compared"] = sharpness_against(frame.color, reference_sharpness)
        f["sharpness_compared"] = round(f["sharpness_compared"], 3)
    elif reference_sharpness is not None and reference_sharpness > 0:
        ratio = f["sharpness"] / reference_sharpness
    if ratio is not None:
        f["sharpness_ratio"] = round(ratio, 3)
        if f["sharpness_ratio"] < c.min_sharpness_ratio:
            r.failures.append(
                f"blurred: sharpness {f['sharpness_ratio']:.2f} of the reference frame's "
                f"< {c.min_sharpness_ratio} (arm still moving?)"
            )
    if previous_timestamp is not None and frame.timestamp <= previous_timestamp:
        r.failures.append(
            f"stale frame: timestamp {frame.timestamp:.6f} is not newer than the previous "
            f"frame's {previous_timestamp:.6f} (the camera stopped streaming?)"
        )
    elif frame.timestamp in seen_timestamps:
        r.failures.append(
            f"stale frame: timestamp {frame.timestamp:.6f} was delivered before (the camera "
            "stopped streaming?)"
        )
    f["age_after_settle_s"] = None if captured_at is None else round(captured_at - not_before, 4)
    if captured_at is not None and captured_at < not_before:
        r.failures.append(
            f"frame taken {not_before - captured_at:.3f} s before the end of the motion + "
            "settle time"
        )
    if frame.depth_timestamp is not None:
        f["pair_skew_s"] = round(abs(frame.depth_timestamp - frame.timestamp), 6)
        if f["pair_skew_s"] > c.max_pair_skew_s:
            r.failures.append(
                f"color and depth {f['pair_skew_s'] * 1000:.1f} ms apart > "
                f"{c.max_pair_skew_s * 1000:.0f} ms (not one moment)"
            )
    if tool_speed is not None:
        f["tool_speed"] = round(float(tool_speed), 5)
        if tool_speed > c.max_tool_speed:
            r.failures.append(
                f"arm still moving at {tool_speed * 1000:.1f} mm/s > "
                f"{c.max_tool_speed * 1000:.1f} mm/s"
            )
    return r
