"""A background frame that holds something the frame does not: an object left in the
workcell during the background pass (label_frame rejects the frame with that reason)."""

from __future__ import annotations

import cv2
import numpy as np

from labeler.config import LabelerConfig
from labeler.passes import PassResult, Scene, subsample
from labeler.pipeline3d import align_view, decide3d
from robot_io.types import Intrinsics

# an empty workcell's surface seen in front of the frame's over more than this share of the
# image: something stood there in the background pass that is gone in the frame
GONE_FRAC = 0.005


def left_in_background(
    coarse: PassResult,
    bg_depth: np.ndarray | None,
    scene: Scene,
    K: Intrinsics,
    step: int,
    cfg: LabelerConfig,
) -> str | None:
    """The reason when the background frame holds something the frame does not: a region
    where the frame's depth lies farther than the background frame's (nothing placed makes
    depth recede), the background frame's depth there lies nearer than the surface around
    it (stood_there), and either the frame's points there are off the model (the model was
    fused with the thing in it) or the background frame's are (it was not). A transparent
    object also makes depth recede, but where the frame sees through it both frames agree
    with the model, and where its refraction reads beyond the workcell's surface the
    background frame shows that surface continuing. bg_depth: the depth of the background
    frame (full resolution) that the 2D pipeline compared against, None without one."""
    r2 = coarse.r2
    if r2 is None or r2.behind is None or bg_depth is None or scene.model is None:
        return None
    if np.count_nonzero(r2.behind) < GONE_FRAC * r2.behind.size:
        # what is gone lies where the depth receded: too few such pixels for any region
        # to reach the limit (the usual frame: the background frame's points are not needed)
        return None
    gone = r2.behind & (coarse.r3.evidence > 0)
    bg_depth = subsample(bg_depth, step)
    a = align_view(bg_depth, K, scene.T_model_camera, scene.model, scene.T_corr, {})
    bg3 = decide3d(
        a, scene.model, cfg.pipeline3d, scene.noise, make_mask=False,
        noise_map=None if scene.noise_map is None else subsample(scene.noise_map, step),
    )  # fmt: skip
    gone |= r2.behind & (bg3.evidence > 0)
    if coarse.roi is not None:
        gone &= coarse.roi
    gone &= stood_there(gone, bg_depth, scene.noise, cfg)
    gone = cv2.morphologyEx(gone.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, _, st, _ = cv2.connectedComponentsWithStats(gone, connectivity=8)
    largest = int(st[1:, cv2.CC_STAT_AREA].max()) if n > 1 else 0
    if largest < GONE_FRAC * gone.size:
        return None
    return (
        f"the background frame shows something that is gone in the frame ({largest / gone.size:.1%}"
        " of the image lies in front of the frame's depth there): was an object left in the "
        "workcell during the background pass?"
    )


def stood_there(
    region: np.ndarray, bg_depth: np.ndarray, noise: tuple[float, float], cfg: LabelerConfig
) -> np.ndarray:
    """(h, w) bool: the pixels of `region` where the background frame's depth lies nearer
    than the surface around their part of it (the plane through the background depth on a
    2 px ring around each connected part, fitted in inverse depth, which is linear in the
    image along any plane) by more than noise_k depth sigmas (fg_distance_m at least): a
    thing stood there in the background pass. Where the background continues the surface
    around, nothing did, and a frame reading farther there sees through or into something
    placed (a transparent object's refraction: the simulator's water bottle read 6 cm and
    more behind the bin's floor, and 0.5-0.8 % of a view looked like something left in the
    background pass)."""
    out = np.zeros(region.shape, bool)
    n, lab = cv2.connectedComponents(region.astype(np.uint8), connectivity=8)
    a, b = noise
    c3 = cfg.pipeline3d
    grow = np.ones((5, 5), np.uint8)
    for i in range(1, n):
        part = lab == i
        ring = (cv2.dilate(part.view(np.uint8), grow) > 0) & ~region & (bg_depth > 0)
        inside = part & (bg_depth > 0)
        if np.count_nonzero(ring) < 3 or not inside.any():
            out |= part  # no surface around to compare with: it may have stood there
            continue
        v, u = np.nonzero(ring)
        A = np.column_stack([u, v, np.ones_like(u)]).astype(np.float64)
        coef = np.linalg.lstsq(A, 1.0 / bg_depth[ring].astype(np.float64), rcond=None)[0]
        v, u = np.nonzero(inside)
        w = coef[0] * u + coef[1] * v + coef[2]
        z_around = np.where(w > 0, 1.0 / np.maximum(w, 1e-9), np.inf)
        z = bg_depth[inside].astype(np.float64)
        tol = np.maximum(c3.fg_distance_m, c3.noise_k * (a + b * z * z))
        out[v, u] = z < z_around - tol
    return out
