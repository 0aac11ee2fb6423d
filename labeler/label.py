"""label_frame: one object frame (and the background frame of its viewpoint) to a Label.

    label = label_frame(frame, background_frame, model, config)
    label.mask (H, W) uint8   label.confidence (H, W) uint8   label.accepted, .quality, .reason

The steps, each a function:
1. check_inputs: a frame that cannot be labeled at all (no pose, no depth, a background
   frame of another resolution or camera) is rejected with its reason;
2. register (labeler.registration): the image registration to the background frame (ECC);
3. align_frame (labeler.alignment): the frame's points (subsampled) against the background
   model at the arm's pose, ICP when the residual or the registration says the background
   moved; a range scale that drifted against the background frame is taken out of the
   frame's depth first when that alone fits the model; an alignment ICP cannot make keeps
   the arm's pose unless the background evidently moved, and the frame fails then;
4. background_for_2d: after a background motion, the background frame re-projected along
   it (so 2D compares like with like), and the depth noise measured against it (and
   against it as the image registration resamples it: labeler.depth_noise.measured_noise);
5. coarse pass: 3D, 2D and fusion on the frame subsampled to `fuse.coarse_width_px`, which
   also measures the frame-wide statistics (gain, thresholds);
6. fine pass: the same at full resolution on the crop around what the coarse pass found;
7. quality: the score and the reason of a rejection.

Bad input never raises: a missing background frame, a resolution or intrinsics mismatch,
an all-zero depth image or an ICP that did not converge give accepted=False and a reason
(and a mask when one could still be computed).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labeler.alignment import Frames, align_frame, model_misfit
from labeler.background import BackgroundModel
from labeler.compensate import compensate_background, fill_behind_edges, fill_from_model
from labeler.config import LabelerConfig
from labeler.depth_noise import measured_noise, noise_model, unchanged_depth
from labeler.left_in_background import left_in_background
from labeler.passes import (
    PassResult,
    Scene,
    View,
    coarse_config,
    run_pass,
    subsample,
    upsample,
)
from labeler.pipeline2d import warp_depth
from labeler.pipeline3d import (
    Aligned3D,
    Result3D,
    align_view,
    bridged,
    clean_mask,
    decide3d,
)
from labeler.prescanned import RenderedBackground
from labeler.quality import score_frame
from labeler.registration import (
    Registration,
    gray,
    register,
    register_ecc,
)
from labeler.roi import project_roi, surface_roi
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


class _Clock:
    """Milliseconds per step, for Label.timing_ms."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()
        self.ms: dict[str, float] = {}

    def since(self, name: str, t: float) -> None:
        self.ms[name] = (time.perf_counter() - t) * 1000

    def done(self) -> dict[str, float]:
        self.ms["total"] = (time.perf_counter() - self.t0) * 1000
        return {k: round(v, 2) for k, v in self.ms.items()}


# ---- step 1: inputs -------------------------------------------------------------------------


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


# ---- step 4: what 2D compares against -------------------------------------------------------


def moving_warp(M: np.ndarray) -> np.ndarray | None:
    """The registration's warp M (2, 3), or None where it is the identity to within 1e-3
    (the passes then compare pixel for pixel)."""
    return None if np.abs(M - np.eye(2, 3, dtype=np.float32)).max() < 1e-3 else M


@dataclass
class Background2D:
    """Step 4: what the 2D pipeline compares against. color (H, W, 3) / depth (H, W): the
    background frame, re-projected along the background's motion when `compensated`;
    unseen: (H, W) bool frame pixels the background says nothing about (None if not
    compensated): no background point maps to them and the coloured model could not fill
    them, or the re-projection shows a surface that a nearer one covers (those are not
    filled: the model's colours at an occluding edge mix its two sides too);
    filled_px: unseen pixels of the re-projection that the coloured model filled;
    hidden_px: pixels whose re-projected surface a nearer one covers (compensate.hidden_behind)."""

    color: np.ndarray
    depth: np.ndarray
    unseen: np.ndarray | None
    compensated: bool
    registration: Registration
    filled_px: int = 0
    hidden_px: int = 0
    # (H, W) bool pixels the background's model never saw though the 2D pipeline has a
    # background there (compensate.fill_behind_edges; None: none)
    model_blind: np.ndarray | None = None

    def registered_depth(self) -> np.ndarray:
        """The depth the 2D pipeline compares the frame's with: resampled along the image
        registration onto the frame's pixels."""
        M = moving_warp(self.registration[0])
        if M is None:
            return self.depth
        h, w = self.depth.shape
        return warp_depth(self.depth, M, (w, h))

    def depths(self) -> tuple[np.ndarray, ...]:
        """The depth as it is and, when the registration moves it, as registered."""
        registered = self.registered_depth()
        return (self.depth,) if registered is self.depth else (self.depth, registered)


def background_for_2d(
    frames: Frames,
    background: RGBDFrame,
    model: BackgroundModel | None,
    T_corr: np.ndarray,
    registration: Registration,
    cfg: LabelerConfig,
    clock: _Clock,
) -> Background2D:
    moved = float(np.linalg.norm(T_corr[:3, 3]))
    if model is None or moved <= cfg.fuse.moved_m:
        # a background rendered from a model does not know the colour of every pixel
        unseen = getattr(background, "unseen", None)
        return Background2D(background.color, background.depth, unseen, False, registration)
    tc = time.perf_counter()
    c, d, unseen, hidden, uncovered = compensate_background(background, frames.full, model, T_corr)
    registration = register_ecc(gray(frames.full.color), gray(c), cfg.pipeline2d)
    before = int(unseen.sum())
    c, d, unseen = fill_from_model(c, d, unseen, frames.full, model, T_corr)
    filled = before - int(unseen.sum())
    behind = None
    if model.of_one_view:
        # a model of this view's background frame alone never saw what the motion uncovered
        # behind an edge (its rendering mixes the two sides there): the farther side's
        # surface stands in, and the model is blind there (a background pass's model fills
        # such a strip from the other views)
        c, d, behind = fill_behind_edges(c, d, uncovered, frames.full.intrinsics.width)
        unseen = unseen & ~behind
    clock.since("compensate", tc)
    return Background2D(
        c, d, unseen | hidden, True, registration, filled, int(hidden.sum()), model_blind=behind
    )


def registration_stats(bg: Background2D | None) -> dict[str, Any] | None:
    if bg is None:
        return None
    warp, cc, ok, note = bg.registration
    return {
        "registered": ok,
        "ecc_cc": cc,
        "shift_px": [round(float(warp[0, 2]), 2), round(float(warp[1, 2]), 2)],
        "note": note,
        "compensated_motion": bg.compensated,
        **(
            {
                "unseen_px": int(bg.unseen.sum()),
                "filled_from_model_px": bg.filled_px,
                "hidden_px": bg.hidden_px,
                **(
                    {"filled_behind_edges_px": int(bg.model_blind.sum())}
                    if bg.model_blind is not None
                    else {}
                ),
            }
            if bg.compensated and bg.unseen is not None
            else {}
        ),
    }


# ---- steps 5-6: the coarse and the fine pass ------------------------------------------------


def coarse_pass(
    frames: Frames,
    step: int,
    scene: Scene,
    bg: Background2D | None,
    cfg: LabelerConfig,
    aligned: Aligned3D | None,
    roi_full: np.ndarray | None = None,
) -> PassResult:
    """Step 5: every stage on the frame subsampled by `step`. roi_full: (H, W) bool, the
    workcell's image (None: the projection of the model's interior box)."""
    f = frames.full
    H, W = f.intrinsics.height, f.intrinsics.width
    same = step == frames.step
    view = View(
        frames.coarse.color if same else subsample(f.color, step),
        frames.coarse.depth if same else subsample(f.depth, step),
        f.intrinsics.scaled(step),
        image_px=(H * W) // (step * step),
        roi=None if roi_full is None else subsample(roi_full, step),
        noise_b=None if scene.noise_map is None else subsample(scene.noise_map, step),
    )
    if bg is not None:
        warp = bg.registration[0]
        view.background = (subsample(bg.color, step), subsample(bg.depth, step))
        M = np.hstack([warp[:, :2], (warp[:, 2] / step)[:, None]]).astype(np.float32)
        view.M = moving_warp(M)
        view.unseen = None if bg.unseen is None else subsample(bg.unseen, step)
        view.model_blind = None if bg.model_blind is None else subsample(bg.model_blind, step)
        if not scene.rendered:  # the background in both: where the colour noise shows
            h, w = view.depth.shape
            view.still = unchanged_depth(
                view.depth, warp_depth(view.background[1], view.M, (w, h)), step=2
            )
    return run_pass(
        view, scene, coarse_config(cfg), with_stability=False, coarse=True, aligned=aligned
    )


def crop_box(cand: np.ndarray, step: int, margin: int, H: int, W: int) -> tuple[int, ...]:
    """(x0, y0, x1, y1): the full-resolution box around the coarse candidate mask."""
    ys, xs = np.nonzero(cand)
    y0, y1 = max(step * int(ys.min()) - margin, 0), min(step * int(ys.max()) + step + margin, H)
    x0, x1 = max(step * int(xs.min()) - margin, 0), min(step * int(xs.max()) + step + margin, W)
    return x0, y0, x1, y1


def fine_pass(
    frames: Frames,
    box: tuple[int, ...],
    scene: Scene,
    bg: Background2D | None,
    coarse: PassResult,
    cfg: LabelerConfig,
    roi_full: np.ndarray | None = None,
) -> PassResult:
    """Step 6: every stage at full resolution on the crop `box` (x0, y0, x1, y1)."""
    f = frames.full
    K = f.intrinsics
    x0, y0, x1, y1 = box
    crop = np.s_[y0:y1, x0:x1]
    view = View(
        np.ascontiguousarray(f.color[crop]),
        np.ascontiguousarray(f.depth[crop]),
        K.cropped(x0, y0, x1, y1),
        image_px=K.width * K.height,
        glob=None if coarse.r2 is None else coarse.r2.glob,
        noise_b=None if scene.noise_map is None else scene.noise_map[crop],
    )
    if roi_full is None and scene.model is not None:
        roi_full = project_roi(scene.model, f.T_world_camera, K, scene.T_corr)
    view.roi = None if roi_full is None else roi_full[crop]
    if bg is not None:
        warp = bg.registration[0]
        A, t = warp[:, :2], warp[:, 2]
        view.background = (bg.color, bg.depth)
        view.M = np.hstack([A, (A @ np.array([x0, y0], np.float32) + t)[:, None]]).astype(
            np.float32
        )
        view.unseen = None if bg.unseen is None else bg.unseen[crop]
        view.model_blind = None if bg.model_blind is None else bg.model_blind[crop]
    return run_pass(view, scene, cfg)


def single_pipeline_masks(
    coarse: PassResult, step: int, H: int, W: int, cfg: LabelerConfig
) -> tuple[np.ndarray | None, np.ndarray]:
    """Each pipeline alone (for benchmarks): its coarse mask cleaned as at full resolution."""
    min_h = int(cfg.pipeline2d.min_component_frac * H * W / (step * step))
    mask2d = None
    if coarse.r2 is not None:
        m2 = coarse.r2.score > 1.0
        if coarse.roi is not None:
            m2 &= coarse.roi
        m2 = clean_mask(m2, cfg.pipeline2d.open_px, cfg.pipeline2d.close_px, min_h)
        mask2d = upsample(m2, H, W, step)
    m3 = clean_mask(coarse.r3.mask, cfg.pipeline3d.open_px, cfg.pipeline3d.close_px, min_h)
    return mask2d, upsample(m3, H, W, step)


# ---- the whole label ------------------------------------------------------------------------


def label_frame(
    frame: RGBDFrame,
    background_frame: RGBDFrame | None,
    background_model: BackgroundModel | None,
    config: LabelerConfig | None = None,
    single_masks: bool = False,
    objects: int = 1,
    roi: np.ndarray | None = None,
) -> Label:
    """Label one object frame; see the module docstring. background_model None: the 2D
    pipeline alone (a view without a 3D background); background_frame None: the 3D pipeline
    alone (when config.require_background_frame allows it). single_masks: also fill
    Label.mask2d / mask3d (each pipeline alone, for benchmarks). objects: how many objects
    the round placed (the mask may have that many components). roi: (H, W) bool where the
    object may be, instead of the workcell's image (labeler.clutter: the workcell interior
    when the background frame is a cluttered round, whose surface is not the workcell's).

    Coarse to fine: every stage runs once on the frame subsampled to `fuse.coarse_width_px`
    (which also measures the frame-wide statistics: gain, thresholds, noise), then again at
    full resolution on the crop around what the coarse pass found, so that full-resolution
    work is spent where the object is."""
    cfg = config or LabelerConfig()
    clock = _Clock()
    stats: dict[str, Any] = {}
    bad = check_inputs(frame, background_frame)
    if bad is not None:
        return _rejected(bad, stats, clock.ms)
    # a depth with a regular grid of hole lines (re-projected into the colour camera) has
    # them bridged where the depths on both sides agree
    frame, background_frame = bridged(frame), bridged(background_frame)
    assert frame.T_world_camera is not None
    K = frame.intrinsics
    H, W = K.height, K.width
    model = background_model
    stats["pipelines"] = _pipelines(model, background_frame, cfg)
    if model is None and background_frame is None:
        return _rejected(
            "no background frame and no background model for this view: nothing to compare "
            "the frame with (give a background pass or a pre-scanned model, --model)",
            stats, clock.ms,
        )  # fmt: skip
    if (
        model is not None
        and not model.interior_from_background
        and project_roi(model, frame.T_world_camera, K.scaled(8), np.eye(4)) is None
    ):
        return _rejected(
            "the workcell lies behind the camera at this pose: check the session's "
            "T_world_workcell and the camera pose (T_world_camera)",
            stats, clock.ms,
        )  # fmt: skip
    frames = Frames.of(frame, cfg.fuse.coarse_step(W))
    stats["coarse_step"] = frames.step

    def icp_failed(a: Aligned3D) -> Label:
        assert model is not None and a.failure is not None
        r3 = decide3d(a, model, cfg.pipeline3d, noise_model(cfg, None))
        stats["pipeline3d"] = r3.stats
        m = upsample(r3.mask, H, W, frames.step).astype(np.uint8)
        return _rejected(
            a.failure, stats, clock.ms, mask=m, confidence=np.zeros_like(m), mask3d=m > 0
        )

    rendered = isinstance(background_frame, RenderedBackground)
    # step 2: register
    registration = None
    if rendered:  # rendered at the frame's own pose: nothing to register
        registration = (
            np.eye(2, 3, dtype=np.float32),
            1.0,
            True,
            "background rendered at the pose",
        )
    elif background_frame is not None:
        t = time.perf_counter()
        registration = register(frame, background_frame, cfg)
        clock.since("register", t)
    # step 3: align
    a3 = None
    if model is not None:
        t = time.perf_counter()
        frame, frames, a3 = align_frame(
            frame, frames, model, registration, background_frame, rendered, cfg, stats
        )
        clock.since("align3d", t)
        if a3.failure is not None:
            return icp_failed(a3)
    T_corr = np.eye(4) if a3 is None else a3.T_correction
    moved = float(np.linalg.norm(T_corr[:3, 3]))
    stats["background_moved_m"] = round(moved, 4)
    misfit = 0.0 if a3 is None else model_misfit(a3, model, cfg)
    stats["model_misfit_m"] = round(misfit, 5)
    # step 4: the background 2D compares against, and the depth noise
    bg = None
    if background_frame is not None:
        assert registration is not None
        bg = background_for_2d(frames, background_frame, model, T_corr, registration, cfg, clock)
    # a rendered background is no second sensor frame: the depth noise is not measured on it
    noise, noise_map = measured_noise(
        frame.depth, () if rendered or bg is None else bg.depths(), frame.intrinsics.fx, cfg
    )
    stats["depth_noise_b"] = round(noise[1], 6)
    if noise_map is not None:  # where the sensor re-read the surface: b raised there
        raised = noise_map > np.float32(1.001 * noise[1])
        stats["depth_noise_local"] = {
            "raised_share": round(float(np.count_nonzero(raised)) / raised.size, 4),
            "b_max": round(float(noise_map.max()), 6),
        }
    scene = Scene(
        model, frame.T_world_camera, T_corr, {} if a3 is None else a3.stats, noise,
        compensated=bg is not None and bg.compensated, moved=moved,
        registration=registration_stats(bg), rendered=rendered, misfit=misfit,
        noise_map=noise_map,
        projector_offset_m=None if model is None or rendered
        else model.source.get("projector", {}).get("offset_m"),
    )  # fmt: skip
    roi_full = None
    if model is None or model.interior_from_background:
        roi_full = workcell_image(frame, background_frame)
        stats["roi"] = {"from": "background surface", "pixels": int(roi_full.sum())}
    if roi is not None:
        roi_full = roi
        stats["roi"] = {"from": "given", "pixels": int(roi_full.sum())}
    if background_frame is None and cfg.require_background_frame:
        assert model is not None
        r3 = decide3d(
            align_view(frame.depth, K, scene.T_model_camera, model, T_corr, scene.stats3d),
            model, cfg.pipeline3d, noise, misfit_m=misfit,
        )  # fmt: skip
        stats["pipeline3d"] = r3.stats
        m = r3.mask.astype(np.uint8)
        return _rejected(
            "the background frame of this viewpoint is missing; only the 3D pipeline ran",
            stats, clock.ms, mask=m, confidence=np.zeros_like(m), mask3d=r3.mask,
        )  # fmt: skip

    # step 5: coarse pass
    t = time.perf_counter()
    step = frames.step
    coarse = coarse_pass(frames, step, scene, bg, cfg, a3, roi_full)
    if not coarse.fused.mask.any() and step > 2:
        # nothing at this step: a 2 px sliver of a thin object seen edge-on can fall between
        # the sampled rows; look again at step 2 before calling the frame empty
        step = 2
        coarse = coarse_pass(frames, step, scene, bg, cfg, None, roi_full)
        stats["coarse_retry"] = True
    clock.since("coarse", t)
    bad_background = background_mismatch(bg, rendered) or left_in_background(
        coarse, None if bg is None else bg.depth, scene, K.scaled(step), step, cfg
    )
    mask2d = mask3d = None
    if single_masks:
        mask2d, mask3d = single_pipeline_masks(coarse, step, H, W, cfg)

    # step 6: fine pass
    mask = np.zeros((H, W), bool)
    conf = np.zeros((H, W), np.uint8)
    fine = None
    if coarse.fused.mask.any():
        t = time.perf_counter()
        box = crop_box(coarse.fused.mask, step, cfg.fuse.crop_margin_px, H, W)
        fine = fine_pass(frames, box, scene, bg, coarse, cfg, roi_full)
        x0, y0, x1, y1 = box
        crop = np.s_[y0:y1, x0:x1]
        mask[crop] = fine.fused.mask
        conf[crop] = fine.fused.confidence
        if mask3d is not None:
            mask3d[crop] = fine.r3.mask
        if mask2d is not None and fine.r2 is not None:
            mask2d[crop] = fine.r2.mask
        clock.since("fine", t)
        stats["crop"] = [x0, y0, x1, y1]
    result = fine or coarse
    if model is not None:
        stats["pipeline3d"] = result.r3.stats
    if result.r2 is not None:
        stats["pipeline2d"] = result.r2.stats

    # step 7: quality
    t = time.perf_counter()
    if fine is not None:
        quality, reason, qstats = score_frame(
            fine.fused.mask, fine.fused.confidence, fine.r2, fine.r3, cfg.quality,
            fine.fused.stats["components"], fine.fused.stats.get("stability"),
            image_px=H * W, objects=objects,
        )  # fmt: skip
    else:
        quality, reason, qstats = score_frame(
            mask, conf, None, _empty3(H, W), cfg.quality, coarse.fused.stats["components"],
            coarse.fused.stats.get("stability"), image_px=H * W, objects=objects,
        )  # fmt: skip
    clock.since("quality", t)
    if result.r2 is not None and model is not None:
        v = result.r3.valid
        a, b = result.r2.mask & v, result.r3.mask & v
        u = int(np.count_nonzero(a | b))
        stats["agreement_iou"] = round(int(np.count_nonzero(a & b)) / u, 4) if u else 1.0
    stats["quality"] = qstats
    stats["fuse"] = result.fused.stats
    if model is None:
        mask3d = None
    if bad_background is not None:
        reason, quality = bad_background, 0.0
    return Label(
        mask.astype(np.uint8), conf, reason is None, round(quality, 4), reason, stats,
        clock.done(), mask2d=mask2d, mask3d=mask3d,
    )  # fmt: skip


def background_mismatch(bg: Background2D | None, rendered: bool) -> str | None:
    """The reason the background frame cannot be this view's, or None: the image
    registration failed even on the pixels that did not change."""
    if bg is None or rendered or bg.registration[2]:
        return None
    return (
        f"the background frame does not match this view ({bg.registration[3]}): is it from "
        "another viewpoint, or did the camera move between the two?"
    )


def _pipelines(
    model: BackgroundModel | None, background: RGBDFrame | None, cfg: LabelerConfig
) -> dict[str, Any]:
    """label.json's record of which pipelines run on this frame, and why not."""
    out: dict[str, Any] = {}
    if model is None:
        out["3d"] = {"ran": False, "why": "no background model for this view"}
    else:
        out["3d"] = {"ran": True, "model": model.source.get("kind", "?"),
                     "frame": model.source.get("frame", "workcell")}  # fmt: skip
    if background is None:
        why = "no background frame of this viewpoint"
        if cfg.require_background_frame and model is not None:
            why += " (require_background_frame: the frame is rejected)"
        out["2d"] = {"ran": False, "why": why}
    else:
        out["2d"] = {"ran": True}
        if getattr(background, "unseen", None) is not None:
            out["2d"]["background"] = "rendered from the model (no background frame)"
    return out


def workcell_image(frame: RGBDFrame, background: RGBDFrame | None) -> np.ndarray:
    """(H, W) bool: the workcell's image when no interior box bounds it: the background
    frame's own surface (labeler.roi.surface_roi); the whole image when even that is
    unknown (no background frame, or no surface under the image center)."""
    H, W = frame.intrinsics.height, frame.intrinsics.width
    roi = None if background is None else surface_roi(background.depth)
    return np.ones((H, W), bool) if roi is None else roi


def _empty3(H: int, W: int) -> Result3D:
    z = np.zeros((H, W), np.float32)
    return Result3D(np.zeros((H, W), bool), z, np.zeros((H, W), bool), z, np.eye(4))
