"""quality: a score in [0, 1] per frame and the reason when it is rejected.

The score is the product of factors that each fall when one way of failing shows:
- 3D support: of the fused mask's valid-depth pixels, how many the 3D pipeline or a 2D cue
  that shading cannot fake supports (a mask made of brightness changes alone is suspect),
  when they are a tenth of the mask (SUPPORT_DEPTH_SHARE);
- agreement: where the 3D pipeline is sure of foreground, 2D should see a change too (a
  failed registration or ICP shows as disagreement); pixels where 2D had no background to
  compare with (silenced: a re-projected background's unseen pixels) count in neither;
- registration: the image registration's fit (labeler.registration.register); ICP fitness and
  RMSE when it ran;
- fragmentation: the mask should be one or few components, not confetti;
- boundary confidence: the mean per-pixel confidence along the mask's edge;
- stability: the IoU of the masks made with looser and stricter thresholds (a mask that
  hangs on evidence near its thresholds is likely wrong: transparent objects against a dark
  background, slivers of thin objects seen edge-on);
- plausibility: not empty (min_pixels), not most of the image (max_fraction).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from labeler.config import QualityConfig
from labeler.pipeline2d import Result2D
from labeler.pipeline3d import Result3D

# the support factor needs depth in this share of the mask: below it the mask is an object
# the depth sensor does not see, and its few pixels with depth lie along its edge
SUPPORT_DEPTH_SHARE = 0.1

# the start of every reason this score gives (the other reasons name the input or the step)
LOW_QUALITY = "low quality"


def _ramp(x: float, lo: float, hi: float) -> float:
    """0 at or below lo, 1 at or above hi, linear between."""
    if hi <= lo:
        return 1.0 if x >= hi else 0.0
    return float(np.clip((x - lo) / (hi - lo), 0.0, 1.0))


def score_frame(
    mask: np.ndarray,
    confidence: np.ndarray,
    r2: Result2D | None,
    r3: Result3D,
    cfg: QualityConfig,
    components: int,
    stability: float | None = None,
    image_px: int | None = None,
    objects: int = 1,
) -> tuple[float, str | None, dict[str, Any]]:
    """(quality, reason or None, factors). `mask` may be a crop of the frame; image_px is
    the whole frame's pixel count."""
    H, W = mask.shape
    n = int(np.count_nonzero(mask))
    factors: dict[str, float] = {}
    if n < cfg.min_pixels:
        return (
            0.0,
            f"no object found: the mask has {n} pixels (need >= {cfg.min_pixels})",
            {"pixels": n},
        )
    frac = n / (H * W if image_px is None else image_px)
    if frac > cfg.max_fraction:
        return (
            0.0,
            f"implausible mask: {frac:.0%} of the image (expected <= {cfg.max_fraction:.0%})",
            {"pixels": n},
        )
    valid = r3.valid & mask
    pos3 = r3.evidence > 0
    if r2 is not None:
        strong2 = np.maximum(r2.chroma_score, r2.depth_score) > 1.0
        change2 = r2.score > 1.0
        # where 2D was silenced (no background to compare with) it neither supports nor
        # disagrees: those pixels are left out of both ratios
        heard = ~r2.silenced if r2.silenced is not None else np.ones_like(valid)
        nv = int(np.count_nonzero(valid & heard))
        supported = int(np.count_nonzero(valid & heard & (pos3 | strong2)))
        # judged on the mask's pixels with depth, when it has some: an object without an
        # IR return (black foam) has a few at its edge, which alone decided its support
        judged = nv > max(20, SUPPORT_DEPTH_SHARE * n)
        factors["support"] = _ramp(supported / nv, 0.6, 0.9) if judged else 1.0
        sure3 = (r3.evidence > 0.5) & r3.mask & heard
        ns = int(np.count_nonzero(sure3))
        agree = int(np.count_nonzero(sure3 & change2)) / ns if ns > 20 else 1.0
        factors["agreement"] = _ramp(agree, cfg.agreement_floor, 0.85)
        factors["registration"] = _ramp(
            float(r2.stats.get("ecc_cc", 0.0)), cfg.registration_floor, cfg.registration_full
        )
    if r3.stats.get("icp_ran") and r3.failure is None and not r3.stats.get("pose_kept"):
        fit = float(r3.stats.get("icp_fitness", 0.0))
        factors["icp"] = _ramp(fit, 0.4, 0.7)
    # fragmentation: share of the mask in its largest components (one per placed object)
    m8 = mask.astype(np.uint8)
    ncomp, lab, st, _ = cv2.connectedComponentsWithStats(m8, connectivity=8)
    areas = np.sort(st[1:, cv2.CC_STAT_AREA])[::-1] if ncomp > 1 else np.zeros(0)
    largest = int(areas[: max(objects, 1)].sum())
    factors["compact"] = _ramp(largest / n, 0.5, 0.85)
    # boundary confidence
    edge = m8 - cv2.erode(m8, np.ones((3, 3), np.uint8))
    e = edge > 0
    bconf = float(confidence[e].mean() / 255.0) if e.any() else 1.0
    factors["boundary"] = _ramp(bconf, 0.15, 0.45)
    if stability is not None:
        factors["stability"] = _ramp(stability, cfg.stability_floor, cfg.stability_full)
    q = float(np.prod(list(factors.values()))) if factors else 1.0
    worst = min(factors, key=factors.get) if factors else None
    reason = None
    if q < cfg.min_quality:
        explain = {
            "support": "most of the mask is a brightness change that neither 3D nor colour supports",
            "agreement": "the 2D and 3D pipelines disagree where 3D sees an object",
            "registration": "the image registration to the background frame is poor",
            "icp": "the ICP alignment to the background model is poor",
            "compact": "the mask is fragmented into many pieces",
            "boundary": "the mask boundary is uncertain",
            "stability": "the mask changes a lot with the thresholds (weak evidence)",
        }
        reason = f"{LOW_QUALITY} {q:.2f} < {cfg.min_quality}: {explain.get(worst, worst)}"
    factors_r = {k: round(v, 3) for k, v in factors.items()}
    return q, reason, {"factors": factors_r, "pixels": n, "components": components}
