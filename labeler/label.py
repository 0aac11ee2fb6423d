"""label_frame: one object frame (and the background frame of its viewpoint) to a Label.

    label = label_frame(frame, background_frame, model, config)
    label.mask (H, W) uint8   label.confidence (H, W) uint8   label.accepted, .quality, .reason

Bad input never raises: a missing background frame, a resolution or intrinsics mismatch,
an all-zero depth image or an ICP that did not converge give accepted=False and a reason
(and a mask when one could still be computed).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from labeler.background import BackgroundModel
from labeler.config import LabelerConfig
from labeler.fuse import fuse
from labeler.pipeline2d import Result2D, gray, measure_depth_noise, pipeline2d, register_ecc
from labeler.pipeline3d import Result3D, align3d, camera_points, decide3d
from labeler.quality import score_frame
from robot_io.poses import invert
from robot_io.types import RGBDFrame


@dataclass
class Label:
    """mask: (H, W) uint8, 0 = background, k = k-th object (1 for the placed object).
    confidence: (H, W) uint8 0..255. mask2d / mask3d: (H, W) bool, each pipeline alone (None
    when that pipeline could not run)."""

    mask: np.ndarray | None
    confidence: np.ndarray | None
    accepted: bool
    quality: float
    reason: str | None
    stats: dict[str, Any] = field(default_factory=dict)
    timing_ms: dict[str, float] = field(default_factory=dict)
    mask2d: np.ndarray | None = None
    mask3d: np.ndarray | None = None


def _rejected(reason: str, stats: dict[str, Any], timing: dict[str, float], **kw: Any) -> Label:
    return Label(
        kw.pop("mask", None), kw.pop("confidence", None), False, 0.0, reason, stats, timing, **kw
    )


def _noise(cfg: LabelerConfig, measured_b: float | None) -> tuple[float, float]:
    """(a, b) of the depth noise sigma(z) = a + b z^2: b measured when possible (never below
    half the configured value), else the configured value."""
    b = cfg.pipeline2d.depth_noise_b
    if measured_b is not None:
        b = max(measured_b, 0.5 * b)
    return cfg.pipeline2d.depth_noise_a, b


def check_inputs(frame: RGBDFrame, background: RGBDFrame | None) -> str | None:
    """The reason a frame cannot be labeled with its background frame, or None."""
    if frame.T_world_camera is None:
        return "the frame has no T_world_camera (camera pose); cannot place its points"
    if not np.any(frame.depth > 0):
        return "the depth image is all zeros (no depth return at all); the 3D pipeline has nothing"
    if background is None:
        return None
    a, b = frame.intrinsics, background.intrinsics
    if (a.width, a.height) != (b.width, b.height):
        return (
            f"resolution mismatch: frame is {a.width}x{a.height}, its background frame is "
            f"{b.width}x{b.height}"
        )
    K1, K2 = a.K, b.K
    if not np.allclose(K1, K2, rtol=1e-4, atol=1e-3):
        return (
            "intrinsics mismatch between the frame and its background frame: "
            f"fx,fy,cx,cy {a.fx:.2f},{a.fy:.2f},{a.cx:.2f},{a.cy:.2f} vs "
            f"{b.fx:.2f},{b.fy:.2f},{b.cx:.2f},{b.cy:.2f}"
        )
    return None


def project_roi(
    model: BackgroundModel, T_world_camera: np.ndarray, K: Any, T_corr: np.ndarray
) -> np.ndarray | None:
    """(H, W) bool: the image of the keep box (convex hull of its projected corners), or
    None when a corner is behind the camera (then no ROI restriction)."""
    lo, hi = model.keep_box
    corners = np.array(
        [[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    T = invert(T_world_camera) @ model.T_world_workcell @ invert(T_corr)
    c = (T @ corners.T).T[:, :3]
    if np.any(c[:, 2] <= 0.01):
        return None
    uv = np.column_stack([K.fx * c[:, 0] / c[:, 2] + K.cx, K.fy * c[:, 1] / c[:, 2] + K.cy])
    uv = np.clip(uv, -1e4, 1e4).astype(np.int32)
    hull = cv2.convexHull(uv)
    roi = np.zeros((K.height, K.width), np.uint8)
    cv2.fillConvexPoly(roi, hull, 1)
    return roi > 0


def compensate_background(
    background: RGBDFrame, frame: RGBDFrame, model: BackgroundModel, T_corr: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The background frame as it would look after the workcell moved by the ICP correction
    (T_corr maps the frame's points onto the model, so the workcell moved by inv(T_corr)):
    each background pixel's point is moved and projected into the frame's camera; the
    background image is resampled along that flow (backward map x - flow(x)). Returns the
    color, the depth and (H, W) bool `unseen`: frame pixels no background point maps to."""
    K = background.intrinsics
    H, W = K.height, K.width
    cam, idx, _ = camera_points(background.depth, K)
    T = (
        invert(frame.T_world_camera)
        @ model.T_world_workcell
        @ invert(T_corr)
        @ model.T_workcell_world
        @ background.T_world_camera
    )
    p = cv2.transform(cam, T[:3].astype(np.float32)).reshape(-1, 3)
    z = np.maximum(p[:, 2], 1e-6)
    u = K.fx * p[:, 0] / z + K.cx
    v = K.fy * p[:, 1] / z + K.cy
    vv, uu = np.divmod(idx, W)
    flow = np.zeros((H * W, 2), np.float32)
    flow[idx, 0] = u - uu
    flow[idx, 1] = v - vv
    wgt = np.zeros(H * W, np.float32)
    wgt[idx] = 1.0
    newz = np.zeros(H * W, np.float32)
    newz[idx] = p[:, 2]
    # fill the flow into depth holes: normalised box filter at quarter resolution
    fl = flow.reshape(H, W, 2)
    wg = wgt.reshape(H, W)
    small = (W // 4, H // 4)
    fs = cv2.resize(fl * wg[..., None], small, interpolation=cv2.INTER_AREA)
    ws = cv2.resize(wg, small, interpolation=cv2.INTER_AREA)
    fs = cv2.blur(fs, (9, 9))
    ws = cv2.blur(ws, (9, 9))
    filled = cv2.resize(
        fs / np.maximum(ws, 1e-3)[..., None], (W, H), interpolation=cv2.INTER_LINEAR
    )
    fl = np.where(wg[..., None] > 0, fl, filled)
    gu, gv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    # backward map: the source x' of frame pixel x solves x' + flow(x') = x; two fixed-point
    # steps (the flow varies fast on surfaces seen at a grazing angle)
    fl = np.ascontiguousarray(fl, np.float32)
    map_x = gu - fl[..., 0]
    map_y = gv - fl[..., 1]
    for _ in range(2):
        f2 = cv2.remap(fl, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        map_x = gu - f2[..., 0]
        map_y = gv - f2[..., 1]
    color = cv2.remap(
        background.color, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    depth = cv2.remap(
        newz.reshape(H, W),
        map_x,
        map_y,
        cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    # frame pixels no background point lands on (surfaces the background frame never saw,
    # uncovered by the motion): the background image says nothing about them
    covered = np.zeros(H * W, np.uint8)
    u0 = np.floor(u).astype(np.int32)
    v0 = np.floor(v).astype(np.int32)
    for du in (0, 1):  # splat each point on the 2 x 2 pixels around it
        for dv in (0, 1):
            ui, vi = u0 + du, v0 + dv
            inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
            covered[vi[inside] * W + ui[inside]] = 1
    covered = cv2.morphologyEx(covered.reshape(H, W), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    # where the background itself had no depth, there was no point to move: not "unseen"
    covered |= (background.depth == 0).astype(np.uint8)
    unseen = 1 - covered
    # next to depth discontinuities the flow of the near and the far side differ and the
    # backward map mixes them: no reliable background there either
    dz = depth.copy()
    dz[dz == 0] = np.nan
    jump = np.zeros((H, W), np.uint8)
    tol = 0.015 + 0.02 * np.nan_to_num(dz, nan=0.0)
    jx = np.abs(np.diff(dz, axis=1)) > tol[:, 1:]
    jy = np.abs(np.diff(dz, axis=0)) > tol[1:]
    jump[:, 1:] |= jx
    jump[:, :-1] |= jx
    jump[1:] |= jy
    jump[:-1] |= jy
    unseen = cv2.dilate(unseen | jump, np.ones((3, 3), np.uint8)) > 0
    return color, depth, unseen


def label_frame(
    frame: RGBDFrame,
    background_frame: RGBDFrame | None,
    background_model: BackgroundModel,
    config: LabelerConfig | None = None,
) -> Label:
    """Label one object frame; see the module docstring."""
    cfg = config or LabelerConfig()
    t0 = time.perf_counter()
    timing: dict[str, float] = {}
    stats: dict[str, Any] = {}
    bad = check_inputs(frame, background_frame)
    if bad is not None:
        return _rejected(bad, stats, timing)
    a3 = align3d(frame, background_model, cfg.pipeline3d)
    timing["align3d"] = (time.perf_counter() - t0) * 1000
    if a3.failure is not None:
        r3 = decide3d(a3, background_model, cfg.pipeline3d, _noise(cfg, None))
        stats["pipeline3d"] = r3.stats
        m = r3.mask.astype(np.uint8)
        return _rejected(
            a3.failure, stats, timing, mask=m, confidence=np.zeros_like(m), mask3d=r3.mask
        )
    registration = None
    if (
        background_frame is not None
        and not a3.stats.get("icp_ran")
        and cfg.pipeline3d.icp == "auto"
    ):
        # the 3D residual can miss a workcell that slid along its big surfaces; the image
        # registration cannot: a large shift means the background moved, so align in 3D
        tr = time.perf_counter()
        registration = register_ecc(gray(frame.color), gray(background_frame.color), cfg.pipeline2d)
        timing["register"] = (time.perf_counter() - tr) * 1000
        warp, _, ok, _ = registration
        if not ok or float(np.hypot(warp[0, 2], warp[1, 2])) > cfg.pipeline3d.icp_trigger_shift_px:
            a3 = align3d(frame, background_model, cfg.pipeline3d, force_icp=True)
            registration = None
            if a3.failure is not None:
                r3 = decide3d(a3, background_model, cfg.pipeline3d, _noise(cfg, None))
                stats["pipeline3d"] = r3.stats
                m = r3.mask.astype(np.uint8)
                return _rejected(
                    a3.failure, stats, timing, mask=m, confidence=np.zeros_like(m), mask3d=r3.mask
                )
    moved = float(np.linalg.norm(a3.T_correction[:3, 3]))
    if moved > cfg.fuse.moved_m:
        registration = None
    bg_color = bg_depth = None
    unseen = None
    compensated = False
    if background_frame is not None:
        bg_color, bg_depth = background_frame.color, background_frame.depth
        if moved > cfg.fuse.moved_m:
            tc = time.perf_counter()
            bg_color, bg_depth, unseen = compensate_background(
                background_frame, frame, background_model, a3.T_correction
            )
            compensated = True
            timing["compensate"] = (time.perf_counter() - tc) * 1000
    # depth noise, measured against the (motion-compensated) background frame
    noise_b = None
    if bg_depth is not None:
        b, n = measure_depth_noise(frame.depth, bg_depth)
        noise_b = b if n >= 200 and b > 0 else None
    noise = _noise(cfg, noise_b)
    stats["depth_noise_b"] = round(noise[1], 6)
    td = time.perf_counter()
    r3: Result3D = decide3d(a3, background_model, cfg.pipeline3d, noise)
    timing["decide3d"] = (time.perf_counter() - td) * 1000
    timing.update({f"3d_{k}": round(v, 2) for k, v in r3.timing_ms.items()})
    stats["pipeline3d"] = r3.stats
    mask3d = r3.mask
    roi = project_roi(background_model, frame.T_world_camera, frame.intrinsics, r3.T_correction)
    stats["background_moved_m"] = round(moved, 4)
    if background_frame is None or bg_color is None or bg_depth is None:
        m = mask3d.astype(np.uint8)
        if cfg.require_background_frame:
            return _rejected(
                "the background frame of this viewpoint is missing; only the 3D pipeline ran",
                stats, timing, mask=m, confidence=np.zeros_like(m), mask3d=mask3d,
            )  # fmt: skip
        fused = fuse(None, r3, roi, cfg.fuse)
        r2: Result2D | None = None
    else:
        t2 = time.perf_counter()
        r2 = pipeline2d(
            frame.color, frame.depth, bg_color, bg_depth, cfg.pipeline2d, noise[1],
            tolerance_px=cfg.pipeline2d.tolerance_px + (1 if compensated else 0),
            registration=registration,
        )  # fmt: skip
        if unseen is not None:
            r2.silence(unseen)
        if roi is not None:
            r2.mask &= roi
        timing["pipeline2d"] = (time.perf_counter() - t2) * 1000
        timing.update({f"2d_{k}": round(v, 2) for k, v in r2.timing_ms.items()})
        stats["pipeline2d"] = {**r2.stats, "compensated_motion": compensated}
        t3 = time.perf_counter()
        fused = fuse(
            r2, r3, roi, cfg.fuse, moved_uncompensated=not r2.registered, compensated=compensated
        )
        timing["fuse"] = (time.perf_counter() - t3) * 1000
    t4 = time.perf_counter()
    quality, reason, qstats = score_frame(
        fused.mask, fused.confidence, r2, r3, cfg.quality, fused.stats["components"],
        fused.stats.get("stability"),
    )  # fmt: skip
    timing["quality"] = (time.perf_counter() - t4) * 1000
    if r2 is not None:
        v = r3.valid
        a, b2 = r2.mask & v, r3.mask & v
        u = int((a | b2).sum())
        stats["agreement_iou"] = round(int((a & b2).sum()) / u, 4) if u else 1.0
    stats["quality"] = qstats
    stats["fuse"] = fused.stats
    timing["total"] = (time.perf_counter() - t0) * 1000
    timing = {k: round(v, 2) for k, v in timing.items()}
    return Label(
        fused.mask.astype(np.uint8),
        fused.confidence,
        reason is None,
        round(quality, 4),
        reason,
        stats,
        timing,
        mask2d=None if r2 is None else r2.mask,
        mask3d=mask3d,
    )
