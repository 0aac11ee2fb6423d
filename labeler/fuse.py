"""fuse: one mask from the 2D and 3D evidence, with a per-pixel confidence.

- Where depth is valid the 3D decision leads: a point off the background model (inside the
  workcell) is foreground whatever 2D says.
- A valid-depth point the 3D pipeline calls background is still foreground when 2D sees a
  change that shading cannot explain (chromaticity, or a depth step against the background
  frame of the same view): thin objects lying flat (3D cannot separate 3 mm from noise),
  the bottom of an object where it touches the floor, transparent objects (the sensor sees
  through them, so 3D sees the background behind). A brightness-only change there is
  shading (a changed light) and is ignored.
- Where depth is missing, 2D decides (including brightness and vanished depth; a change of
  brightness alone where the background had no depth either, a shadow's along the sensor's
  holes, counts only beside other evidence); where 2D is
  silent, the 3D vote of the valid pixels around the hole that 2D does not see fills it
  (holes along edges of an object 2D cannot tell from the background; where 2D sees the
  object, its edge is 2D's to place).
- If the background moved and 2D could not be compensated for it, 2D only fills holes next
  to 3D foreground.
- Keep the components that belong to the placed object: inside the projected workcell
  interior, above a minimum size; fill holes inside them. A valid-depth point outside the
  interior is never foreground, whatever 2D saw there.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from labeler.config import FuseConfig
from labeler.pipeline2d import Result2D
from labeler.pipeline3d import Result3D, _disk, clean_mask, densify


@dataclass
class Fused:
    mask: np.ndarray  # (H, W) bool
    confidence: np.ndarray  # (H, W) uint8 0..255
    stats: dict[str, Any] = field(default_factory=dict)


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill background regions fully enclosed by the mask (4-connected background). A flood
    fill from a background ring around the image reaches every region that touches the
    border; what it leaves is mask or hole (~0.15 ms on a 300x400 crop, where labeling the
    background's components took ~1.2)."""
    H, W = mask.shape
    if mask.size == 0:
        return mask
    m = mask.astype(np.uint8)
    if m[:, 0].all() and m[:, -1].all() and m[0].all() and m[-1].all():
        return _fill_enclosed(mask, m)  # no background on the border: no ring to start from
    ring = np.zeros((H + 2, W + 2), np.uint8)
    ring[1:-1, 1:-1] = m
    reached = np.zeros((H + 4, W + 4), np.uint8)  # floodFill's mask: 1 px wider all round
    cv2.floodFill(ring, reached, (0, 0), 1, flags=4 | cv2.FLOODFILL_MASK_ONLY | (1 << 8))
    return mask | (reached[2:-2, 2:-2] == 0)


def _fill_enclosed(mask: np.ndarray, m: np.ndarray) -> np.ndarray:
    """fill_holes for a mask that covers the whole border, by labeling the background's
    components: one enclosed region is taken for the background and kept, several are all
    filled (the rule fill_holes always had)."""
    n, lab, st, _ = cv2.connectedComponentsWithStats(1 - m, connectivity=4)
    if n <= 2:
        return mask
    H, W = mask.shape
    x, y, w, h = (st[:, i] for i in range(4))
    border = (x == 0) | (y == 0) | (x + w == W) | (y + h == H)
    hole = ~border
    hole[0] = False
    # label 0 is the mask itself (it was 0 in the inverted image)
    return mask | hole[lab]


def keep_components(
    mask: np.ndarray, roi: np.ndarray | None, min_area: int
) -> tuple[np.ndarray, int]:
    """Components of at least min_area pixels that lie mostly inside the ROI."""
    kept, n, _ = _keep_components(mask, roi, min_area)
    return kept, n


# connectedComponentsWithStats' (count, labels, stats) and which labels are kept
Components = tuple[int, np.ndarray, np.ndarray, np.ndarray]


def _keep_components(
    mask: np.ndarray, roi: np.ndarray | None, min_area: int
) -> tuple[np.ndarray, int, Components | None]:
    """keep_components, and the components it chose from (None when there were none)."""
    n, lab, st, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask, 0, None
    keep = np.zeros(n, bool)
    keep[1:] = st[1:, cv2.CC_STAT_AREA] >= min_area
    if roi is not None:
        inside = np.bincount(lab[roi].ravel(), minlength=n)
        keep &= inside >= 0.5 * st[:, cv2.CC_STAT_AREA]
    return keep[lab], int(keep.sum()), (n, lab, st, keep)


def compose(
    r2: Result2D,
    r3: Result3D,
    roi: np.ndarray | None,
    cfg: FuseConfig,
    moved_uncompensated: bool = False,
    t2: float = 1.0,
    t3: float = 0.0,
    compensated: bool = False,
    cue: tuple[np.ndarray, np.ndarray | None] | None = None,
) -> np.ndarray:
    """The per-pixel fused decision before the component rules, with the 2D cues compared
    against t2 (1 = their thresholds) and the 3D evidence against t3 (0 = its threshold).
    compensated: the background frame was re-projected along a background motion; its
    depth is then no judge where the aligned model is sure of background (the re-projection
    mixes the two sides of every step of the surface). cue: valid_depth_cue's result, when
    the caller composes more than once."""
    valid = r3.valid
    pos3 = (r3.evidence > t3) & valid  # no depth is no evidence, whatever the threshold
    # where depth is missing: 2D (any cue), else the 3D vote of the surrounding points
    if moved_uncompensated:
        near3 = cv2.dilate(r3.mask.astype(np.uint8), _disk(3)) > 0
        two_d_valid = np.zeros_like(valid)
        two_d_missing = (r2.score > t2) & near3
        hole_fill = densify(pos3, valid, 5)
        shade = None
    else:
        strong, inside = cue or valid_depth_cue(r2, r3, cfg, compensated)
        two_d_valid = strong > t2
        if inside is not None:
            two_d_valid &= inside
        two_d_missing = r2.score > t2
        # at pixels without depth, a brightness change with neither a colour change nor a
        # lost return is what a shadow (or any change of the light) does there (_shade): it
        # counts only beside the other evidence (an object's edge, where the lost-return cue
        # fades), or a shadow's band along the workcell's sensor holes joins the object it
        # touches
        shade = two_d_missing & ~valid & _shade(r2, cfg, t2)
        two_d_missing &= ~shade
        # ... of the surrounding points that 2D does not see: where 2D sees the object next
        # to a hole, the edge is 2D's to place (the vote of the points inside would grow the
        # mask by a pixel into the dropout band along the edge and the projector's shadow)
        hole_fill = densify(pos3 & ~two_d_missing, valid, 5)
    raw = np.where(valid, pos3 | two_d_valid, two_d_missing | hole_fill)
    if shade is not None and shade.any():
        raw |= shade & (cv2.dilate(raw.astype(np.uint8), _SHADE_REACH) > 0)
    if roi is not None:
        raw &= roi
    if cfg.median_px > 0:
        # a median drops isolated pixels and 1 px spurs but keeps 2 px slivers (an
        # opening would erase a thin object seen edge-on)
        raw = cv2.medianBlur(raw.astype(np.uint8), 2 * cfg.median_px + 1) > 0
    return clean_mask(raw, cfg.open_px, 2, 0)


def valid_depth_cue(
    r2: Result2D, r3: Result3D, cfg: FuseConfig, compensated: bool = False
) -> tuple[np.ndarray, np.ndarray | None]:
    """compose's 2D evidence at valid depth, whatever the thresholds: (the strongest cue
    (h, w) float32, (h, w) bool where a change may count (None: everywhere))."""
    # brightness alone at valid depth only when the light did not change (a changed
    # light moves the shading of every surface), and only where it got brighter (a
    # transparent or shiny object adds light; a shadow falling there only takes some)
    wv = np.float32(cfg.value_weight_valid if _steady_light(r2, cfg) else 0.0)
    value = r2.value_score * wv
    if r2.darker is not None:
        np.copyto(value, np.float32(0.0), where=r2.darker)
    depth2 = r2.depth_score
    if compensated:
        depth2 = np.where(r3.evidence <= -0.5, np.float32(0.0), depth2)
    strong = np.maximum(r2.chroma_score, depth2)
    np.maximum(strong, value, out=strong)
    inside = None
    if r3.outside is not None:
        # a surface seen outside the workcell interior is not an object of it, whatever
        # changed there (a neighbouring tote, a person, the rack); a reading farther than
        # the empty workcell's surface is no surface (seen through or off an object)
        outside = r3.outside if r2.behind is None else r3.outside & ~r2.behind
        inside = ~outside
    return strong, inside


def stability(
    mask: np.ndarray,
    r2: Result2D,
    r3: Result3D,
    roi: np.ndarray | None,
    cfg: FuseConfig,
    moved_uncompensated: bool,
    compensated: bool = False,
    cue: tuple[np.ndarray, np.ndarray | None] | None = None,
) -> float:
    """IoU, near the mask, of the decisions made with looser and stricter thresholds: close
    to 1 when every cue is far from its threshold, low when the mask hangs on weak evidence.
    cue: as for compose."""
    if not mask.any():
        return 0.0
    near = cv2.dilate(mask.astype(np.uint8), _disk(6)) > 0
    lo = compose(r2, r3, roi, cfg, moved_uncompensated, 0.7, -0.3, compensated, cue) & near
    hi = compose(r2, r3, roi, cfg, moved_uncompensated, 1.5, 0.5, compensated, cue) & near
    u = int(np.count_nonzero(lo | hi))
    return int(np.count_nonzero(lo & hi)) / u if u else 0.0


_SHADE_REACH = np.ones((7, 7), np.uint8)  # 3 px: the band where the blurred lost-return cue fades


def _shade(r2: Result2D, cfg: FuseConfig, t2: float = 1.0) -> np.ndarray | bool:
    """(H, W) bool: a brightness change with neither a colour change (chroma within t2 of
    its threshold) nor a lost return. Over pixels the sensor never measured (its holes
    along the workcell's edges) that is what a shadow does, or any change of the light: not
    an object without depth (those lose the return the background had, or change the
    colour). With a steady light only where it got darker (a shadow only takes light).
    False when 2D did not say (no darker or vanished map)."""
    if r2.darker is None or r2.vanished is None:
        return False
    shade = (r2.chroma_score <= t2) & ~r2.vanished
    if _steady_light(r2, cfg):
        shade &= r2.darker
    return shade


def _steady_light(r2: Result2D, cfg: FuseConfig) -> bool:
    """The light did not change: every channel's gain against the background within
    steady_gain of 1."""
    gain = np.asarray(r2.stats.get("gain", [1.0, 1.0, 1.0]), np.float64)
    return bool(np.all(np.abs(gain - 1.0) < cfg.steady_gain))


def fuse(
    r2: Result2D | None,
    r3: Result3D,
    roi: np.ndarray | None,
    cfg: FuseConfig,
    moved_uncompensated: bool = False,
    compensated: bool = False,
    image_px: int | None = None,
    with_stability: bool = True,
    moved: float = 0.0,
) -> Fused:
    H, W = r3.mask.shape
    valid = r3.valid
    pos3 = r3.evidence > 0
    min_area = max(int(cfg.min_component_frac * (H * W if image_px is None else image_px)), 1)
    stats: dict[str, Any] = {}
    if r2 is None:
        raw = r3.mask.copy()
        conf_f = np.clip(np.abs(r3.evidence), 0, 1)
        # in depth holes: how clear the vote of the valid pixels around was
        k = 7
        num = cv2.boxFilter(pos3.astype(np.float32), -1, (k, k), normalize=False)
        den = cv2.boxFilter(valid.astype(np.float32), -1, (k, k), normalize=False)
        vote = np.abs(2 * num / np.maximum(den, 1) - 1)
        conf_f = np.where(valid, conf_f, np.where(den > 0, vote, 0))
        conf = (conf_f * 255).astype(np.uint8)
        mask, n = keep_components(raw, roi, min_area)
    else:
        # the cue at valid depth serves every compose (the stability's two as well)
        cue = None if moved_uncompensated else valid_depth_cue(r2, r3, cfg, compensated)
        raw = compose(r2, r3, roi, cfg, moved_uncompensated, compensated=compensated, cue=cue)
        # confidence: margin of the deciding cue
        c3 = np.clip(np.abs(r3.evidence), 0, 1)
        c2 = np.clip(np.abs(r2.score - 1.0), 0, 1)
        conf_f = np.where(
            valid & pos3, np.maximum(c3, 0.5), np.where(valid, np.maximum(c3, c2), c2)
        )
        conf = (conf_f * 255).astype(np.uint8)
        mask, n, comps = _keep_components(raw, roi, min_area)
        if r3.absent:
            mask, n = _supported_2d(mask, r2, r3.valid, cfg)
        else:
            mask, n = _supported(mask, r2, r3, cfg, moved, comps)
        if with_stability:
            stats["stability"] = round(
                stability(mask, r2, r3, roi, cfg, moved_uncompensated, compensated, cue), 4
            )
    if cfg.fill_holes:
        mask = fill_holes(mask)
    conf = np.where(mask, np.maximum(conf, 1), conf).astype(np.uint8)
    return Fused(mask, conf, {"components": n, "pixels": int(np.count_nonzero(mask)), **stats})


def _supported_2d(
    mask: np.ndarray, r2: Result2D, valid: np.ndarray, cfg: FuseConfig
) -> tuple[np.ndarray, int]:
    """Without a 3D pipeline: keep the components that a cue shading cannot fake supports
    (a colour change or a depth step against the background frame, on at least
    support2d_frac of the component), or that are mostly without depth (no return)."""
    n, lab, st, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask, 0
    area = st[:, cv2.CC_STAT_AREA].astype(np.float64)
    strong = np.maximum(r2.chroma_score, r2.depth_score) > 1.0
    idx = np.flatnonzero(lab)
    lab_i = lab.ravel()[idx]
    n_strong = np.bincount(lab_i, weights=strong.ravel()[idx], minlength=n)
    n_valid = np.bincount(lab_i, weights=valid.ravel()[idx], minlength=n)
    keep = (n_strong >= cfg.support2d_frac * area) | (n_valid < 0.5 * area)
    keep[0] = False
    return keep[lab], int(keep.sum())


def _supported(
    mask: np.ndarray,
    r2: Result2D,
    r3: Result3D,
    cfg: FuseConfig,
    moved: float,
    comps: Components | None,
) -> tuple[np.ndarray, int]:
    """Keep the components that belong to a placed object: those the 3D pipeline supports,
    those mostly without depth (2D's domain), those lifted off the background surface
    (thin objects: their points sit a few mm off the model, background points do not), and
    unless the background moved, those with a strong colour change (transparent objects:
    the sensor sees the background through them). comps: the components _keep_components
    made `mask` of (its kept ones are the mask's components: no second labeling); None when
    there were none."""
    if comps is None:
        return mask, 0
    n, lab, st, kept = comps
    if not kept.any():
        return mask, 0
    valid = r3.valid
    area = st[:, cv2.CC_STAT_AREA].astype(np.float64)
    # sums over the mask's pixels only (the mask is small, the image is not)
    idx = np.flatnonzero(mask)
    lab_i = lab.ravel()[idx]
    val_i = valid.ravel()[idx]
    n_valid = np.bincount(lab_i, weights=val_i, minlength=n)
    ev_i = r3.evidence.ravel()[idx]
    n_pos3 = np.bincount(lab_i, weights=ev_i > 0, minlength=n)
    # hysteresis: 3D support counts when part of it is clearly off the model (twice the
    # threshold), not only just above it (where a model's own errors put background points)
    n_core3 = np.bincount(lab_i, weights=ev_i > 1.0, minlength=n)
    # (distance is 0 without depth)
    sum_d = np.bincount(lab_i, weights=r3.distance.ravel()[idx], minlength=n)
    sum_c = np.bincount(lab_i, weights=r2.chroma_score.ravel()[idx], minlength=n)
    sub = (slice(None, None, 3), slice(None, None, 3))
    bg = (valid & ~mask)[sub]
    bg_d = float(r3.distance[sub][bg].mean()) if bg.any() else 0.0
    lift = max(cfg.lift_min_m, cfg.lift_factor * bg_d)
    mean_d = sum_d / np.maximum(n_valid, 1)
    no_depth = n_valid < 0.5 * area
    if r2.darker is not None and r2.vanished is not None:
        # a component made mostly of shade is not an object without depth (_shade)
        shade = _shade(r2, cfg)
        no_depth &= np.bincount(lab_i, weights=shade.ravel()[idx], minlength=n) < 0.8 * area
    keep = (
        ((n_pos3 >= np.maximum(cfg.support3d_frac * area, 5)) & (n_core3 >= 3))
        | no_depth
        | ((mean_d >= lift) & (n_valid > 0))
    )
    strong = cfg.strong_chroma * (cfg.strong_chroma_moved if moved > cfg.large_move_m else 1.0)
    keep |= sum_c / area >= strong
    keep &= kept  # the components _keep_components dropped are not in the mask (nor is 0)
    return keep[lab], int(keep.sum())
