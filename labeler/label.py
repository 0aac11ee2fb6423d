"""label_frame: one object frame (and the background frame of its viewpoint) to a Label.

    label = label_frame(frame, background_frame, model, config)
    label.mask (H, W) uint8   label.confidence (H, W) uint8   label.accepted, .quality, .reason

Bad input never raises: a missing background frame, a resolution or intrinsics mismatch,
an all-zero depth image or an ICP that did not converge give accepted=False and a reason
(and a mask when one could still be computed).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from labeler.background import BackgroundModel
from labeler.config import LabelerConfig
from labeler.fuse import fuse
from labeler.pipeline2d import Result2D, gray, measure_depth_noise, pipeline2d, register_ecc
from labeler.pipeline3d import (
    Result3D,
    align3d,
    align_view,
    camera_points,
    clean_mask,
    decide3d,
)
from labeler.quality import score_frame
from robot_io.poses import invert
from robot_io.types import Intrinsics, RGBDFrame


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
    if not frame.depth.any():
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
    if not np.allclose(K1, K2, rtol=1e-4, atol=1e-3) or not np.allclose(a.D, b.D, atol=1e-6):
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
    uv = np.clip(K.project(c), -1e4, 1e4).astype(np.int32)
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
    p[:, 2] = np.maximum(p[:, 2], 1e-6)
    uv = K.project(p)
    u, v = uv[:, 0], uv[:, 1]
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


def _sub(K: Intrinsics, s: int) -> Intrinsics:
    """Intrinsics of the image subsampled by s (pixel (u, v) = full-resolution (s u, s v))."""
    return K.scaled(s)


class _LazyFrame:
    """depth and intrinsics of a frame subsampled by s, made on first use."""

    def __init__(self, frame: RGBDFrame, s: int) -> None:
        self._frame, self._s = frame, s
        self._depth: np.ndarray | None = None

    @property
    def depth(self) -> np.ndarray:
        if self._depth is None:
            self._depth = np.ascontiguousarray(self._frame.depth[:: self._s, :: self._s])
        return self._depth

    @property
    def intrinsics(self) -> Intrinsics:
        return _sub(self._frame.intrinsics, self._s)


def _crop(K: Intrinsics, x0: int, y0: int, x1: int, y1: int) -> Intrinsics:
    return K.cropped(x0, y0, x1, y1)


@dataclass
class _Pass:
    r2: Result2D | None
    r3: Result3D
    fused: Any
    roi: np.ndarray | None


def _run_pass(
    color: np.ndarray,
    depth: np.ndarray,
    K: Intrinsics,
    bg: tuple[np.ndarray, np.ndarray] | None,
    M: np.ndarray | None,
    ctx: dict[str, Any],
    cfg: LabelerConfig,
    glob: Any = None,
    unseen: np.ndarray | None = None,
    roi: np.ndarray | None = None,
    image_px: int | None = None,
    with_stability: bool = True,
    coarse: bool = False,
    aligned: Any = None,
) -> _Pass:
    """pipeline3d (under the known alignment), pipeline2d and fuse on one view. A coarse
    pass skips what only the final masks need (cleaned single-pipeline masks)."""
    model = ctx["model"]
    a = aligned
    if a is None:
        a = align_view(depth, K, ctx["T_model_camera"], model, ctx["T_corr"], ctx["stats3d"])
    r3 = decide3d(a, model, cfg.pipeline3d, ctx["noise"], image_px, make_mask=not coarse)
    if roi is None:
        roi = project_roi(model, ctx["T_world_camera"], K, ctx["T_corr"])
    if bg is None:
        return _Pass(None, r3, fuse(None, r3, roi, cfg.fuse, image_px=image_px), roi)
    min2d = int(cfg.pipeline2d.min_component_frac * (image_px or depth.size))
    r2 = pipeline2d(
        color, depth, bg[0], bg[1], cfg.pipeline2d, ctx["noise"][1], M,
        tolerance_px=cfg.pipeline2d.tolerance_px + (1 if ctx["compensated"] else 0),
        glob=glob, registration=ctx["registration"], min_area=min2d, make_mask=not coarse,
    )  # fmt: skip
    if unseen is not None:
        r2.silence(unseen)
    if roi is not None:
        r2.mask &= roi
    fused = fuse(
        r2, r3, roi, cfg.fuse, moved_uncompensated=not r2.registered,
        compensated=ctx["compensated"], image_px=image_px, with_stability=with_stability,
        moved=ctx["moved"],
    )  # fmt: skip
    return _Pass(r2, r3, fused, roi)


def _coarse_config(cfg: LabelerConfig) -> LabelerConfig:
    """The config of the coarse pass: no openings (a 3 px sliver is 1.5 px wide there)."""
    return dataclasses.replace(
        cfg,
        pipeline2d=dataclasses.replace(cfg.pipeline2d, open_px=0, alpha_min=0.0),
        pipeline3d=dataclasses.replace(cfg.pipeline3d, open_px=0),
        fuse=dataclasses.replace(cfg.fuse, open_px=0, median_px=0),
    )


def _up(mask_sub: np.ndarray, H: int, W: int, s: int) -> np.ndarray:
    """(H/s, W/s) bool -> (H, W) nearest."""
    up = np.repeat(np.repeat(mask_sub, s, axis=0), s, axis=1)
    out = np.zeros((H, W), bool)
    out[: up.shape[0], : up.shape[1]] = up[:H, :W]
    return out


def label_frame(
    frame: RGBDFrame,
    background_frame: RGBDFrame | None,
    background_model: BackgroundModel,
    config: LabelerConfig | None = None,
    single_masks: bool = False,
    objects: int = 1,
) -> Label:
    """Label one object frame; see the module docstring. single_masks: also fill
    Label.mask2d / mask3d (each pipeline alone, for benchmarks). objects: how many objects
    the round placed (the mask may have that many components).

    Coarse to fine: every stage runs once on the frame subsampled by 2 (which also measures
    the frame-wide statistics: gain, thresholds, noise), then again at full resolution on
    the crop around what the coarse pass found, so that full-resolution work is spent where
    the object is."""
    cfg = config or LabelerConfig()
    t0 = time.perf_counter()
    timing: dict[str, float] = {}
    stats: dict[str, Any] = {}
    bad = check_inputs(frame, background_frame)
    if bad is not None:
        return _rejected(bad, stats, timing)
    assert frame.T_world_camera is not None
    K = frame.intrinsics
    H, W = K.height, K.width
    st = st0 = max(int(cfg.fuse.coarse_step), 1)
    Kh = _sub(K, st)
    color_h = np.ascontiguousarray(frame.color[::st, ::st])
    depth_h = np.ascontiguousarray(frame.depth[::st, ::st])
    frame_h = RGBDFrame(color_h, depth_h, Kh, frame.T_world_camera)
    model = background_model
    icp_frame = None
    if st > 2:  # ICP points from every 2nd pixel, built only if ICP runs
        icp_frame = _LazyFrame(frame, 2)
    a3 = align3d(frame_h, model, cfg.pipeline3d, icp_frame=icp_frame)
    timing["align3d"] = (time.perf_counter() - t0) * 1000

    def icp_failed(a: Any) -> Label:
        r3 = decide3d(a, model, cfg.pipeline3d, _noise(cfg, None))
        stats["pipeline3d"] = r3.stats
        m = _up(r3.mask, H, W, st).astype(np.uint8)
        return _rejected(
            a.failure, stats, timing, mask=m, confidence=np.zeros_like(m), mask3d=m > 0
        )

    if a3.failure is not None:
        return icp_failed(a3)
    registration = None
    if background_frame is not None:
        tr = time.perf_counter()
        registration = register_ecc(gray(frame.color), gray(background_frame.color), cfg.pipeline2d)
        timing["register"] = (time.perf_counter() - tr) * 1000
        warp, _, ok, _ = registration
        shift = float(np.hypot(warp[0, 2], warp[1, 2]))
        if (
            not a3.stats.get("icp_ran")
            and cfg.pipeline3d.icp == "auto"
            and (not ok or shift > cfg.pipeline3d.icp_trigger_shift_px)
        ):
            # the 3D residual can miss a workcell that slid along its big surfaces; the
            # image registration cannot: a large shift means the background moved
            a3 = align3d(frame_h, model, cfg.pipeline3d, force_icp=True, icp_frame=icp_frame)
            if a3.failure is not None:
                return icp_failed(a3)
    T_corr = a3.T_correction
    moved = float(np.linalg.norm(T_corr[:3, 3]))
    stats["background_moved_m"] = round(moved, 4)
    bg_full: tuple[np.ndarray, np.ndarray] | None = None
    unseen = None
    compensated = False
    if background_frame is not None:
        bg_full = (background_frame.color, background_frame.depth)
        if moved > cfg.fuse.moved_m:
            tc = time.perf_counter()
            c, d, unseen = compensate_background(background_frame, frame, model, T_corr)
            bg_full = (c, d)
            compensated = True
            registration = register_ecc(gray(frame.color), gray(c), cfg.pipeline2d)
            timing["compensate"] = (time.perf_counter() - tc) * 1000
    # depth noise, measured against the (motion-compensated) background frame
    noise_b = None
    if bg_full is not None:
        b, n = measure_depth_noise(frame.depth, bg_full[1])
        noise_b = b if n >= 200 and b > 0 else None
    noise = _noise(cfg, noise_b)
    stats["depth_noise_b"] = round(noise[1], 6)
    reg_stats = None
    warp = np.eye(2, 3, dtype=np.float32)
    if registration is not None:
        warp, cc, ok, note = registration
        reg_stats = {
            "registered": ok,
            "ecc_cc": cc,
            "shift_px": [round(float(warp[0, 2]), 2), round(float(warp[1, 2]), 2)],
            "note": note,
            "compensated_motion": compensated,
        }
    ctx = {
        "model": model,
        "T_model_camera": model.T_workcell_world @ frame.T_world_camera,
        "T_world_camera": frame.T_world_camera,
        "T_corr": T_corr,
        "stats3d": a3.stats,
        "noise": noise,
        "compensated": compensated,
        "moved": moved,
        "registration": reg_stats,
    }
    if background_frame is None and cfg.require_background_frame:
        r3 = decide3d(
            align_view(frame.depth, K, ctx["T_model_camera"], model, T_corr, a3.stats),
            model, cfg.pipeline3d, noise,
        )  # fmt: skip
        stats["pipeline3d"] = r3.stats
        m = r3.mask.astype(np.uint8)
        return _rejected(
            "the background frame of this viewpoint is missing; only the 3D pipeline ran",
            stats, timing, mask=m, confidence=np.zeros_like(m), mask3d=r3.mask,
        )  # fmt: skip

    # ---- coarse pass: the frame subsampled by st -------------------------------------------
    tp = time.perf_counter()
    A, t = warp[:, :2], warp[:, 2]

    def coarse_pass(step: int, aligned: Any) -> _Pass:
        Ks = _sub(K, step)
        cs = color_h if step == st0 else np.ascontiguousarray(frame.color[::step, ::step])
        ds = depth_h if step == st0 else np.ascontiguousarray(frame.depth[::step, ::step])
        bgs = Ms = None
        if bg_full is not None:
            bgs = (
                np.ascontiguousarray(bg_full[0][::step, ::step]),
                np.ascontiguousarray(bg_full[1][::step, ::step]),
            )
            Ms = np.hstack([A, (t / step)[:, None]]).astype(np.float32)
            if np.abs(Ms - np.eye(2, 3, dtype=np.float32)).max() < 1e-3:
                Ms = None
        us = None if unseen is None else np.ascontiguousarray(unseen[::step, ::step])
        return _run_pass(
            cs, ds, Ks, bgs, Ms, ctx, _coarse_config(cfg), unseen=us,
            image_px=(H * W) // (step * step), with_stability=False, coarse=True,
            aligned=aligned,
        )  # fmt: skip

    coarse = coarse_pass(st, a3)
    if not coarse.fused.mask.any() and st > 2:
        # nothing at this step: a 2 px sliver of a thin object seen edge-on can fall between
        # the sampled rows; look again at step 2 before calling the frame empty
        st = 2
        coarse = coarse_pass(st, None)
        stats["coarse_retry"] = True
    timing["coarse"] = (time.perf_counter() - tp) * 1000
    # each pipeline alone, outside the crop: its coarse mask cleaned as at full resolution
    mask2d = mask3d = None
    if single_masks:
        min_h = int(cfg.pipeline2d.min_component_frac * H * W / (st * st))
        if coarse.r2 is not None:
            m2 = coarse.r2.score > 1.0
            if coarse.roi is not None:
                m2 &= coarse.roi
            m2 = clean_mask(m2, cfg.pipeline2d.open_px, cfg.pipeline2d.close_px, min_h)
            mask2d = _up(m2, H, W, st)
        m3 = clean_mask(coarse.r3.mask, cfg.pipeline3d.open_px, cfg.pipeline3d.close_px, min_h)
        mask3d = _up(m3, H, W, st)
    mask = np.zeros((H, W), bool)
    conf = np.zeros((H, W), np.uint8)

    # ---- fine pass: full resolution on the crop around the coarse result ------------------
    cand = coarse.fused.mask
    if cand.any():
        tf = time.perf_counter()
        m = cfg.fuse.crop_margin_px
        ys, xs = np.nonzero(cand)
        y0, y1 = max(st * int(ys.min()) - m, 0), min(st * int(ys.max()) + st + m, H)
        x0, x1 = max(st * int(xs.min()) - m, 0), min(st * int(xs.max()) + st + m, W)
        Kc = _crop(K, x0, y0, x1, y1)
        color_c = np.ascontiguousarray(frame.color[y0:y1, x0:x1])
        depth_c = np.ascontiguousarray(frame.depth[y0:y1, x0:x1])
        M_c = np.hstack([A, (A @ np.array([x0, y0], np.float32) + t)[:, None]]).astype(np.float32)
        roi_full = project_roi(model, frame.T_world_camera, K, T_corr)
        roi_c = None if roi_full is None else roi_full[y0:y1, x0:x1]
        fine = _run_pass(
            color_c, depth_c, Kc, bg_full, M_c if bg_full is not None else None, ctx, cfg,
            glob=None if coarse.r2 is None else coarse.r2.glob,
            unseen=None if unseen is None else unseen[y0:y1, x0:x1],
            roi=roi_c, image_px=H * W,
        )  # fmt: skip
        mask[y0:y1, x0:x1] = fine.fused.mask
        conf[y0:y1, x0:x1] = fine.fused.confidence
        if mask3d is not None:
            mask3d[y0:y1, x0:x1] = fine.r3.mask
        if mask2d is not None and fine.r2 is not None:
            mask2d[y0:y1, x0:x1] = fine.r2.mask
        timing["fine"] = (time.perf_counter() - tf) * 1000
        stats["crop"] = [x0, y0, x1, y1]
        result = fine
    else:
        result = coarse
    r2, r3, fused = result.r2, result.r3, result.fused
    stats["pipeline3d"] = r3.stats
    if r2 is not None:
        stats["pipeline2d"] = r2.stats
    t4 = time.perf_counter()
    quality, reason, qstats = score_frame(
        fused.mask if result is not coarse else mask, fused.confidence if result is not coarse else conf,
        r2 if result is not coarse else None, r3 if result is not coarse else _empty3(H, W),
        cfg.quality, fused.stats["components"], fused.stats.get("stability"), image_px=H * W,
        objects=objects,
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
        mask.astype(np.uint8),
        conf,
        reason is None,
        round(quality, 4),
        reason,
        stats,
        timing,
        mask2d=mask2d,
        mask3d=mask3d,
    )


def _empty3(H: int, W: int) -> Result3D:
    z = np.zeros((H, W), np.float32)
    return Result3D(np.zeros((H, W), bool), z, np.zeros((H, W), bool), z, np.eye(4))
