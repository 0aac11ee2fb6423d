"""Step 3 of label_frame: where the frame sits against the background model.

- `Frames`: the frame at full resolution and subsampled for the coarse pass;
- `align`: against the model at the arm's pose, ICP when the residual or the image
  registration says the background moved; an alignment ICP cannot make keeps the arm's pose
  unless the background evidently moved (`background_evidently_moved`);
- `frame_range_drift` / `drift_explains`: a range scale that drifted between the passes,
  taken out of the frame's depth before the alignment when that alone fits the model;
- `align_frame`: the step as label_frame runs it; `model_misfit`: what is left.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from labeler.background import BackgroundModel
from labeler.config import LabelerConfig
from labeler.depth_noise import noise_model
from labeler.passes import SubsampledFrame, subsample
from labeler.pipeline2d import range_drift
from labeler.pipeline3d import Aligned3D, align3d
from labeler.registration import Registration, registration_says_moved
from robot_io.types import RGBDFrame


@dataclass
class Frames:
    """The frame at full resolution and subsampled for the coarse pass (step `step`)."""

    full: RGBDFrame
    step: int
    coarse: RGBDFrame
    icp: SubsampledFrame | None  # denser points for ICP (twice the coarse), made on demand

    @classmethod
    def of(cls, frame: RGBDFrame, step: int) -> Frames:
        coarse = RGBDFrame(
            subsample(frame.color, step),
            subsample(frame.depth, step),
            frame.intrinsics.scaled(step),
            frame.T_world_camera,
        )
        return cls(frame, step, coarse, SubsampledFrame(frame, step // 2) if step > 2 else None)

    def align(
        self, model: BackgroundModel, cfg: LabelerConfig, force_icp: bool = False
    ) -> Aligned3D:
        return align3d(self.coarse, model, cfg.pipeline3d, force_icp=force_icp, icp_frame=self.icp)


def background_evidently_moved(
    a3: Aligned3D,
    model: BackgroundModel,
    registration: Registration | None,
    background: RGBDFrame | None,
    step: int,
    cfg: LabelerConfig,
) -> bool:
    """Whether the background is evidently not where the model (at the arm's pose) says:
    the image registration succeeded and shows a shift; or the pixels whose depth did not
    change against the background frame (background in both) lie off the model (fewer than
    half within fg_distance_m: the camera pose or the model is wrong); or, without a
    background frame, the residual is icp_reject_factor times what a still background gives.
    A registration that failed says nothing (a full tote does not correlate with the empty
    one), and objects never make background pixels lie off the model."""
    c3 = cfg.pipeline3d
    if registration is not None and registration[2] and registration_says_moved(registration, cfg):
        return True
    if background is not None:
        bg_z = subsample(background.depth, step).ravel()[a3.idx]
        a, b = noise_model(cfg, None)
        thr = np.maximum(c3.fg_distance_m, c3.noise_k * (a + b * a3.z * a3.z))
        same = (bg_z > 0) & (np.abs(a3.z - bg_z) < thr)
        if int(same.sum()) < 100:
            return False
        fit = float(np.mean(a3.dist[same] < c3.fg_distance_m))
        a3.stats["unchanged_fit"] = round(fit, 3)
        return fit < 0.5
    trigger = model.icp_trigger(c3)
    return a3.stats.get("residual_m", 0.0) > c3.icp_reject_factor * trigger


def model_misfit(a3: Aligned3D, model: BackgroundModel, cfg: LabelerConfig) -> float:
    """How much farther (m) this frame's points near the model sit from it than a still
    background's did (the mean distance of the points within 15 mm, after the alignment
    used, minus the model's residual floor): a pre-scanned model's own error, or what is
    left of a pose error. The 3D threshold grows by it."""
    used = "residual_after_m" if np.any(a3.T_correction != np.eye(4)) else "residual_m"
    res = float(a3.stats.get(used, a3.stats.get("residual_m", 0.0)))
    if not np.isfinite(res):
        return 0.0
    return max(0.0, res - model.residual_floor(cfg.pipeline3d))


def frame_range_drift(depth: np.ndarray, background: RGBDFrame, step: int) -> float:
    """pipeline2d.range_drift of a (subsampled by `step`) frame depth against the background
    frame's, pixel for pixel (the view's own background frame, not moved)."""
    bgd = subsample(background.depth, step)
    both = (depth > 0) & (bgd > 0)
    diff = np.where(both, bgd - depth, np.float32(0.0)).astype(np.float32, copy=False)
    return range_drift(diff, bgd, both)


# a drift of the range scale below 0.2 % (1-2 mm at a tote's 0.5-1 m, the depth noise of a
# single pixel there) is left to the depth cues' thresholds; above it the frame's depth is
# rescaled before the alignment
RANGE_DRIFT_RESCALE = 0.002


def _rescaled(frame: RGBDFrame, frames: Frames, drift: float) -> tuple[RGBDFrame, Frames]:
    """The frame with its depth rescaled by 1 / (1 - drift): as the background pass read it."""
    frame = dataclasses.replace(frame, depth=frame.depth * np.float32(1.0 / (1.0 - drift)))
    return frame, Frames.of(frame, frames.step)


def drift_explains(
    frame: RGBDFrame, frames: Frames, drift: float, model: BackgroundModel, cfg: LabelerConfig
) -> tuple[RGBDFrame, Frames, Aligned3D] | None:
    """The frame rescaled by its range drift and its alignment at the arm's pose, when that
    fits the model as a still background does (its residual within the ICP trigger); None
    when it does not."""
    frame, frames = _rescaled(frame, frames, drift)
    off = dataclasses.replace(cfg, pipeline3d=dataclasses.replace(cfg.pipeline3d, icp="off"))
    a3 = frames.align(model, off)
    fits = a3.failure is None and a3.stats["residual_m"] <= a3.stats["icp_trigger_m"]
    return (frame, frames, a3) if fits else None


def align(
    frames: Frames,
    model: BackgroundModel,
    registration: Registration | None,
    background: RGBDFrame | None,
    cfg: LabelerConfig,
) -> Aligned3D:
    """Step 3: the frame against the model at the arm's pose; ICP when the residual says the
    background moved, or when the image registration does (the 3D residual can miss a
    workcell that slid along its big surfaces; the image registration cannot).

    ICP only when it helps: an alignment ICP cannot make (too little overlap, a view of
    mostly one plane that cannot pin the motion down) keeps the arm's pose, unless the
    background evidently moved (the image registration shows it, or the residual is far
    above what a still background gives); only then does the frame fail."""
    a3 = frames.align(model, cfg)
    if (
        registration is not None
        and not a3.stats.get("icp_ran")
        and cfg.pipeline3d.icp == "auto"
        and registration_says_moved(registration, cfg)
    ):
        a3 = frames.align(model, cfg, force_icp=True)
    if a3.failure is None:
        return a3
    if background_evidently_moved(a3, model, registration, background, frames.step, cfg):
        return a3
    a3.stats["icp_refused"] = a3.failure
    a3.stats["pose_kept"] = True
    a3.failure = None
    return a3


def align_frame(
    frame: RGBDFrame,
    frames: Frames,
    model: BackgroundModel,
    registration: Registration | None,
    background_frame: RGBDFrame | None,
    rendered: bool,
    cfg: LabelerConfig,
    stats: dict[str, Any],
) -> tuple[RGBDFrame, Frames, Aligned3D]:
    """Step 3 of label_frame: the frame (its depth rescaled by its range drift where that
    was taken out, stats["range_drift_3d"]) and its alignment to the model."""
    a3 = None
    rescaled = False
    drift = 0.0
    if background_frame is not None and not rendered:
        drift = frame_range_drift(frames.coarse.depth, background_frame, frames.step)
    if abs(drift) >= RANGE_DRIFT_RESCALE and not (
        registration is not None and registration_says_moved(registration, cfg)
    ):
        # a range scale that drifted between the passes moves every surface along its
        # ray by a share of its range, and ICP would take it for a motion (a scale
        # about the camera is nearly a shift along the optical axis): taken out first
        # when the rescaled frame fits the model at the arm's pose, so that the drift
        # explains it all (a workcell that moved leaves a residual ICP must take)
        explained = drift_explains(frame, frames, drift, model, cfg)
        if explained is not None:
            frame, frames, a3 = explained
            rescaled = True
    if a3 is None:
        a3 = align(frames, model, registration, background_frame, cfg)
    if a3.failure is not None and drift != 0.0 and not rescaled:
        # ... and when ICP found no rigid motion that fits
        frame, frames = _rescaled(frame, frames, drift)
        a3 = align(frames, model, registration, background_frame, cfg)
        rescaled = True
    if rescaled:
        stats["range_drift_3d"] = round(drift, 5)
    return frame, frames, a3
