"""The IR projector's shadows: holes beside a nearer surface that are not an object's.

An active depth sensor has no depth where its projector (a D400's second imager) cannot
see the surface: a one-sided band beside every depth edge, f * offset * (1/z_near -
1/z_far) pixels wide (robot_io.projector). An object placed in the workcell casts such a
band onto the background, and the 2D pipeline's vanished-depth cue (the background had
depth, the frame has none) would take the band for the object.

The offset is measured, not assumed: on the background pass, every run of holes along an
image row that separates two surfaces at different depths (a discontinuity, not a gap in
one sloped surface) gives the offset that would explain its width, signed by which side is
nearer. A projector sits on one side for the whole session, so a real one shows as one
sign on nearly every run; holes of other causes (dropouts along edges, dark or glancing
surfaces) fall on both sides (`measure_projector_offset` then gives None and nothing is
explained as shadow).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from robot_io.projector import projector_candidates

# a run counts as a depth discontinuity when the inverse depths on its two sides differ by
# this much (1/m: 2.5 cm at 0.5 m, a 1.5 px band at 40 mm and 615 px) and the step is not
# the continuation of the surface's own slope across the gap (residual > half the step)
MIN_INVERSE_STEP = 0.1
MIN_RUN_PX = 2
# a projector is measured from at least this many runs, this share of them on one side
MIN_RUNS, MIN_SHARE = 40, 0.8
# ... and explains them with an offset no larger than this (m): a depth sensor's projector
# sits in its housing beside its camera (RealSense D400 and Kinect-class sensors: 2-8 cm).
# One-sided runs that need more are another cause's: on the ARC tote pair turned by 90 deg
# (the SR300's baseline then vertical) 44 row runs, 86 % on one side, asked for 0.23-0.62 m,
# and their bands erased the lost-return cue of a black mesh cup (covered 1.00 -> 0.44)
MAX_OFFSET_M = 0.15
# the band is widened by this factor over the measured offset (the median run: half the
# bands are wider), and by one pixel (projector_candidates)
REACH = 1.25


def hole_run_offsets(depth: np.ndarray, fx: float) -> np.ndarray:
    """Signed offsets (m) that would explain each hole run between two surfaces of a depth
    image as the projector's shadow: > 0 where the nearer surface is on the run's right (a
    projector on the camera's +x side), < 0 where it is on the left."""
    H, W = depth.shape
    padded = np.zeros((H, W + 2), np.int8)
    padded[:, 1:-1] = depth > 0
    step = np.diff(padded, axis=1)  # -1: a hole starts at that column, +1: depth resumes
    r, j = np.nonzero(step)
    s = step[r, j]
    i = np.flatnonzero((s[:-1] == -1) & (s[1:] == 1) & (r[:-1] == r[1:]))
    row, j1, j2 = r[i], j[i], j[i + 1]  # holes j1 .. j2 - 1 of row `row`
    ok = (j1 >= 2) & (j2 <= W - 2)
    row, j1, j2 = row[ok], j1[ok], j2[ok]
    zl, zl2 = depth[row, j1 - 1], depth[row, j1 - 2]
    zr, zr2 = depth[row, j2], depth[row, j2 + 1]
    n = (j2 - j1).astype(np.float64)
    slope = 0.5 * ((zl - zl2) + (zr2 - zr))
    residual = np.abs(zr - zl - slope * (n + 1))
    inverse_step = 1.0 / zr - 1.0 / zl  # a run is bounded by valid depth on both sides
    keep = (
        (zl2 > 0)
        & (zr2 > 0)
        & (n >= MIN_RUN_PX)
        & (np.abs(inverse_step) >= MIN_INVERSE_STEP)
        & (residual > 0.5 * np.abs(zr - zl))
    )
    return np.sign(inverse_step[keep]) * n[keep] / (fx * np.abs(inverse_step[keep]))


def measure_projector_offset(
    depths: Sequence[np.ndarray], fx: float
) -> tuple[float | None, dict[str, Any]]:
    """The projector's offset along the camera's x axis (m), measured on background frames'
    holes beside their depth edges; None when they do not show one projector side, or ask
    for an offset beyond MAX_OFFSET_M. Also the evidence: how many runs, the share on the
    majority side (and the implausible offset, when that was the reason)."""
    runs = np.concatenate([hole_run_offsets(d, fx) for d in depths]) if depths else np.zeros(0)
    pos = int((runs > 0).sum())
    share = max(pos, len(runs) - pos) / len(runs) if len(runs) else 0.0
    evidence = {"runs": int(len(runs)), "share": round(float(share), 3)}
    if len(runs) < MIN_RUNS or share < MIN_SHARE:
        return None, evidence
    side = runs[runs > 0] if 2 * pos > len(runs) else runs[runs < 0]
    offset = round(float(np.median(side)), 5)
    if abs(offset) > MAX_OFFSET_M:
        return None, {**evidence, "implausible_offset_m": offset}
    return offset, evidence


def projector_shadow(
    depth: np.ndarray, bg_depth: np.ndarray, fx: float, cx: float, offset_m: float
) -> np.ndarray:
    """(H, W) bool: the frame's new holes (no depth where the background had it) that lie in
    the projector's shadow of the surfaces the frame shows. fx, cx: the view's intrinsics
    (a crop's cx is shifted by its origin)."""
    new_holes = (depth <= 0) & (bg_depth > 0)
    if not new_holes.any():
        return new_holes
    H, W = depth.shape
    z = np.where(depth > 0, depth, bg_depth)  # a hole's surface: the background behind it
    xn = np.broadcast_to(((np.arange(W, dtype=np.float32) - np.float32(cx)) / np.float32(fx)),
                         (H, W))  # fmt: skip
    return projector_candidates(xn, z, offset_m * REACH, fx) & new_holes
