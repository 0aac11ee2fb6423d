"""One labeling pass over one view of a frame: the 3D decision, the 2D differencing and
their fusion, on either the whole frame subsampled (the coarse pass) or a full-resolution
crop around what the coarse pass found (the fine pass).

    view = View(color, depth, K, background=(color, depth), M=warp, roi=roi, image_px=H * W)
    result = run_pass(view, scene, cfg)      # PassResult(r2, r3, fused, roi)

`Scene` holds what every view of the frame shares: the background model and where the
frame sits against it (pose, ICP correction), the depth noise and the image registration.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from labeler.background import BackgroundModel
from labeler.config import LabelerConfig
from labeler.fuse import Fused, fuse
from labeler.pipeline2d import Global2D, Result2D, pipeline2d
from labeler.pipeline3d import Aligned3D, Result3D, align_view, decide3d
from labeler.roi import project_roi
from robot_io.types import Intrinsics, RGBDFrame


@dataclass
class Scene:
    """What all views of one frame share.

    model: the background model (None: no 3D pipeline, 2D alone). T_world_camera: (4, 4)
    the frame's pose. T_corr: (4, 4)
    ICP correction in the model frame (identity when ICP did not run or was refused).
    stats3d: the alignment's statistics. noise: (a, b) of sigma(z) = a + b z^2 (m).
    compensated: the background frame was re-projected along a background motion.
    moved: |translation| of T_corr (m). registration: the image registration's statistics
    (None without a background frame)."""

    model: BackgroundModel | None
    T_world_camera: np.ndarray
    T_corr: np.ndarray
    stats3d: dict[str, Any]
    noise: tuple[float, float]
    compensated: bool = False
    moved: float = 0.0
    registration: dict[str, Any] | None = None
    rendered: bool = False  # the background frame is rendered from a model, not measured
    misfit: float = 0.0  # m: how much farther the frame's background sits from the model
    # the depth sensor's projector offset along x measured on the background pass (m; None:
    # not measured, no shadows explained: labeler.projector_shadows)
    projector_offset_m: float | None = None
    # (H, W) b of sigma(z) = a + b z^2 per pixel where regions are noisier than noise[1]
    # (labeler.depth_noise.local_noise_map; None: noise[1] everywhere)
    noise_map: np.ndarray | None = None

    @property
    def T_model_camera(self) -> np.ndarray:
        assert self.model is not None
        return self.model.T_workcell_world @ self.T_world_camera


@dataclass
class View:
    """One view of the frame: (h, w, 3) color and (h, w) depth with their intrinsics K;
    background: the background frame's (H, W, 3) color and (H, W) depth and M, the (2, 3)
    warp from view pixels to background pixels (None = same pixels); unseen: (h, w) bool
    pixels the background says nothing about; roi: (h, w) bool, the workcell's image (None:
    the projection of the model's interior box, computed here);
    image_px: the whole frame's pixel count in this view's pixels; glob: frame-wide 2D
    statistics (measured on this view when None); noise_b: (h, w) the scene's noise map
    on this view's pixels (None: the scene's b everywhere); still: (h, w) bool pixels whose
    depth did not change against the background's, where the frame-wide colour statistics
    are measured (None: every pixel); model_blind: (h, w) bool pixels the background model
    never saw where the 2D pipeline has a background (None: none)."""

    color: np.ndarray
    depth: np.ndarray
    K: Intrinsics
    background: tuple[np.ndarray, np.ndarray] | None = None
    M: np.ndarray | None = None
    unseen: np.ndarray | None = None
    roi: np.ndarray | None = None
    image_px: int | None = None
    glob: Global2D | None = None
    noise_b: np.ndarray | None = None
    still: np.ndarray | None = None
    model_blind: np.ndarray | None = None


@dataclass
class PassResult:
    r2: Result2D | None
    r3: Result3D
    fused: Fused
    roi: np.ndarray | None


def run_pass(
    view: View,
    scene: Scene,
    cfg: LabelerConfig,
    with_stability: bool = True,
    coarse: bool = False,
    aligned: Aligned3D | None = None,
) -> PassResult:
    """pipeline3d (under the scene's alignment), pipeline2d and fuse on one view. A coarse
    pass skips what only the final masks need (cleaned single-pipeline masks)."""
    model = scene.model
    if model is None:
        r3 = Result3D.without_model(view.depth)
    else:
        a = aligned
        if a is None:
            a = align_view(
                view.depth, view.K, scene.T_model_camera, model, scene.T_corr, scene.stats3d
            )
        r3 = decide3d(
            a, model, cfg.pipeline3d, scene.noise, view.image_px, make_mask=not coarse,
            misfit_m=scene.misfit, noise_map=view.noise_b,
        )  # fmt: skip
    roi = view.roi
    if roi is None and model is not None and not model.interior_from_background:
        roi = project_roi(model, scene.T_world_camera, view.K, scene.T_corr)
    if view.background is None:
        return PassResult(None, r3, fuse(None, r3, roi, cfg.fuse, image_px=view.image_px), roi)
    min2d = int(cfg.pipeline2d.min_component_frac * (view.image_px or view.depth.size))
    bg_color, bg_depth = view.background
    r2 = pipeline2d(
        view.color, view.depth, bg_color, bg_depth, cfg.pipeline2d, scene.noise[1], view.M,
        tolerance_px=cfg.pipeline2d.tolerance_px + (1 if scene.compensated else 0),
        glob=view.glob, registration=scene.registration, min_area=min2d, make_mask=not coarse,
        use_depth=not scene.rendered,
        projector=None if scene.projector_offset_m is None
        else (scene.projector_offset_m, view.K.fx, view.K.cx),
        known=None if view.unseen is None or not scene.rendered else ~view.unseen,
        noise_map=view.noise_b, still=view.still,
    )  # fmt: skip
    blind3d = view.model_blind
    if view.unseen is not None:
        r2.silence(view.unseen)
        if model is not None and model.of_one_view:
            # a model of this view's background frame alone sees what that frame saw: where
            # the re-projected frame says nothing (the border a motion uncovers), nor does it
            blind3d = view.unseen if blind3d is None else view.unseen | blind3d
    if blind3d is not None:
        r3.silence(blind3d)
    if roi is not None:
        r2.mask &= roi
    fused = fuse(
        r2, r3, roi, cfg.fuse, moved_uncompensated=not r2.registered,
        compensated=scene.compensated, image_px=view.image_px, with_stability=with_stability,
        moved=scene.moved,
    )  # fmt: skip
    return PassResult(r2, r3, fused, roi)


def coarse_config(cfg: LabelerConfig) -> LabelerConfig:
    """The config of the coarse pass: no openings (a 3 px sliver is 1.5 px wide there)."""
    return dataclasses.replace(
        cfg,
        pipeline2d=dataclasses.replace(cfg.pipeline2d, open_px=0, alpha_min=0.0),
        pipeline3d=dataclasses.replace(cfg.pipeline3d, open_px=0),
        fuse=dataclasses.replace(cfg.fuse, open_px=0, median_px=0),
    )


def upsample(mask_sub: np.ndarray, H: int, W: int, s: int) -> np.ndarray:
    """(ceil(H/s), ceil(W/s)) bool -> (H, W) nearest."""
    up = np.repeat(np.repeat(mask_sub, s, axis=0), s, axis=1)
    out = np.zeros((H, W), bool)
    out[: up.shape[0], : up.shape[1]] = up[:H, :W]
    return out


def subsample(img: np.ndarray, s: int) -> np.ndarray:
    """Every s-th pixel of every s-th row, contiguous."""
    return np.ascontiguousarray(img[::s, ::s])


class SubsampledFrame:
    """The depth and intrinsics of a frame subsampled by s, made on first use (the ICP
    points, needed only when ICP runs)."""

    def __init__(self, frame: RGBDFrame, s: int) -> None:
        self._frame, self._s = frame, s
        self._depth: np.ndarray | None = None

    @property
    def depth(self) -> np.ndarray:
        if self._depth is None:
            self._depth = subsample(self._frame.depth, self._s)
        return self._depth

    @property
    def intrinsics(self) -> Intrinsics:
        return self._frame.intrinsics.scaled(self._s)
