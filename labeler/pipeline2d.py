"""pipeline2d: register the object frame to the background frame of the same viewpoint, then
difference colour and depth with thresholds that adapt to the measured noise and light.

Registration: ECC (cv2.findTransformECC) coarse to fine on a small pyramid (160 -> 320 px
wide by default), background warped onto the frame. ECC maximises a zero-mean normalised
correlation, so a global gain/offset change of the exposure does not disturb it.

Differencing, after a per-channel gain compensation (median ratio of frame to background:
exposure and colour temperature):
- chromaticity (r, g of rgb / sum): unchanged by shading, exposure and light direction, so
  the main cue; weighted down on dark pixels where it is noise;
- log brightness: catches dark and white objects on a similar hue, with a threshold that
  follows its robust spread (a changed light raises it);
- depth, where both frames have it: the smoothed difference against a range-dependent noise
  sigma(z) = a + b z^2, b measured from the frame (depth noise doubled -> thresholds double);
- depth that vanished where the background had it (objects with no IR return).
Every cue is divided by its threshold; the score is their maximum; score > 1 is foreground,
then opening, closing and small components dropped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from labeler.config import Pipeline2DConfig
from labeler.pipeline3d import clean_mask

MOTIONS = {
    "translation": cv2.MOTION_TRANSLATION,
    "euclidean": cv2.MOTION_EUCLIDEAN,
    "affine": cv2.MOTION_AFFINE,
}


@dataclass
class Result2D:
    """mask: (H, W) bool. score: (H, W) float32 evidence in threshold units (> 1 = change).
    chroma_score / depth_score: the cues that do not fire on shading (for the fusion).
    warp: (2, 3) full-resolution warp (background(W x) ~ frame(x))."""

    mask: np.ndarray
    score: np.ndarray
    chroma_score: np.ndarray
    depth_score: np.ndarray
    value_score: np.ndarray
    warp: np.ndarray
    registered: bool
    stats: dict[str, Any] = field(default_factory=dict)
    timing_ms: dict[str, float] = field(default_factory=dict)

    def silence(self, where: np.ndarray) -> None:
        """No 2D evidence at these (H, W) pixels (the background frame did not see them)."""
        self.mask &= ~where
        for a in (self.score, self.chroma_score, self.depth_score, self.value_score):
            a[where] = 0.0
        self.stats["silenced_px"] = int(where.sum())


def gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def register_ecc(
    frame_gray: np.ndarray, bg_gray: np.ndarray, cfg: Pipeline2DConfig
) -> tuple[np.ndarray, float, bool, str]:
    """(2, 3) warp W with bg(W x) ~ frame(x) at full resolution, the final correlation, ok,
    and a note. Coarse to fine over cfg.ecc_levels (image widths)."""
    H, W = frame_gray.shape
    warp = np.eye(2, 3, dtype=np.float32)
    motion = MOTIONS.get(cfg.ecc_motion)
    if motion is None:
        raise ValueError(f"ecc_motion must be one of {sorted(MOTIONS)}, got {cfg.ecc_motion!r}")
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, cfg.ecc_iterations, cfg.ecc_eps)
    prev_w = None
    cc = 0.0
    for width in cfg.ecc_levels:
        width = min(int(width), W)
        height = max(int(round(H * width / W)), 8)
        if prev_w is not None:
            warp[:, 2] *= width / prev_w
        f = cv2.resize(frame_gray, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
        b = cv2.resize(bg_gray, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
        try:
            cc, warp = cv2.findTransformECC(f, b, warp, motion, criteria, None, cfg.ecc_gauss)
        except cv2.error:
            return np.eye(2, 3, dtype=np.float32), 0.0, False, f"ECC did not converge at {width} px"
        prev_w = width
    # ECC maximises a correlation over the whole image, which a large placed object can pull
    # off; keep the warp only if it lowers the median residual (robust to the object)
    # against no warp at all, on normalised intensities of the finest level
    if prev_w is not None:
        fn = (f - f.mean()) / max(float(f.std()), 1e-3)
        bn = (b - b.mean()) / max(float(b.std()), 1e-3)
        h, w = fn.shape
        inner = (slice(h // 16, h - h // 16), slice(w // 16, w - w // 16))
        warped = cv2.warpAffine(bn, warp, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        r_warp = float(np.median(np.abs(fn - warped)[inner]))
        r_id = float(np.median(np.abs(fn - bn)[inner]))
        if r_id <= r_warp:
            warp = np.eye(2, 3, dtype=np.float32)
        warp[:, 2] *= W / prev_w
    shift = float(np.hypot(warp[0, 2], warp[1, 2]))
    lin = warp[:, :2] - np.eye(2, dtype=np.float32)
    corner = float(np.abs(lin).max() * max(H, W))
    if shift > cfg.ecc_max_shift_px or corner > cfg.ecc_max_shift_px:
        return (
            np.eye(2, 3, dtype=np.float32),
            float(cc),
            False,
            f"ECC shift {shift:.1f} px too large",
        )
    if cc < cfg.ecc_min_cc:
        return np.eye(2, 3, dtype=np.float32), float(cc), False, f"ECC correlation {cc:.2f} too low"
    return warp.astype(np.float32), float(cc), True, ""


def _mad_sigma(x: np.ndarray) -> float:
    """Robust sigma (1.4826 * median absolute value) of a sample of a zero-centred quantity."""
    if x.size == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(x)))


def measure_depth_noise(
    depth: np.ndarray, bg_depth: np.ndarray, step: int = 4
) -> tuple[float, int]:
    """b of sigma(z) = b z^2 from frame - background depth on a pixel subsample (robust:
    the object and edges are outliers). Returns (b, samples)."""
    d = depth[::step, ::step]
    e = bg_depth[::step, ::step]
    m = (d > 0) & (e > 0)
    if m.sum() < 200:
        return 0.0, int(m.sum())
    diff = (d[m] - e[m]) / (e[m] * e[m])
    diff = diff - np.median(diff)
    return _mad_sigma(diff) / np.sqrt(2.0), int(m.sum())


def pipeline2d(
    color: np.ndarray,
    depth: np.ndarray,
    bg_color: np.ndarray,
    bg_depth: np.ndarray,
    cfg: Pipeline2DConfig,
    noise_b: float | None = None,
    tolerance_px: int = 1,
    registration: tuple[np.ndarray, float, bool, str] | None = None,
) -> Result2D:
    """The 2D change mask of a frame against its background frame (same size, same view)."""
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    H, W = depth.shape
    fg = gray(color)
    bgg = gray(bg_color)
    warp, cc, ok, note = registration if registration is not None else register_ecc(fg, bgg, cfg)
    t1 = time.perf_counter()
    timing["register"] = (t1 - t0) * 1000
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    if ok and np.abs(warp - np.eye(2, 3, dtype=np.float32)).max() > 1e-3:
        bgc = cv2.warpAffine(bg_color, warp, (W, H), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        bgd = cv2.warpAffine(
            bg_depth, warp, (W, H), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT, borderValue=0,
        )  # fmt: skip
    else:
        bgc, bgd = bg_color, bg_depth
    t2 = time.perf_counter()
    timing["warp"] = (t2 - t1) * 1000

    # ---- colour: gain compensation, chromaticity and log brightness --------------------
    f = color.astype(np.float32)
    b = bgc.astype(np.float32)
    sub = (slice(None, None, 4), slice(None, None, 4))
    fs, bs = f[sub].reshape(-1, 3), b[sub].reshape(-1, 3)
    ok_px = (bs.min(axis=1) > 12) & (fs.min(axis=1) > 4) & (bs.max(axis=1) < 250)
    gain = np.ones(3, np.float32)
    if ok_px.sum() > 100:
        gain = np.median(fs[ok_px] / bs[ok_px], axis=0).astype(np.float32)
    b *= gain
    fsum = f.sum(axis=2) + np.float32(3.0)
    bsum = b.sum(axis=2) + np.float32(3.0)
    # features r, g chromaticity and log brightness; the background's are widened to their
    # min..max over a (2 r + 1)^2 neighbourhood, so a residual misregistration of r pixels
    # does not show as a change (an object pixel still differs from every background one)
    Ff = np.dstack([f[..., 0] / fsum, f[..., 1] / fsum, np.log(fsum)])
    Fb = np.dstack([b[..., 0] / bsum, b[..., 1] / bsum, np.log(bsum)])
    lmed = float(np.median(Ff[sub][..., 2] - Fb[sub][..., 2]))
    Ff[..., 2] -= np.float32(lmed)
    r = max(int(tolerance_px), 0)
    if r > 0:
        kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        lo = cv2.erode(Fb, kernel)
        hi = cv2.dilate(Fb, kernel)
        d = np.maximum(Ff - hi, 0) + np.maximum(lo - Ff, 0)
    else:
        d = np.abs(Ff - Fb)
    chroma = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
    # chromaticity of dark pixels is noise: weight by the darker of the two brightnesses
    dark = np.minimum(fsum, bsum) * np.float32(1.0 / 120.0)
    np.minimum(dark, np.float32(1.0), out=dark)
    chroma *= dark
    logv = d[..., 2]
    cs = chroma[sub]
    ls = logv[sub]
    sig_c = _mad_sigma(cs - np.median(cs))
    sig_v = _mad_sigma(ls - np.median(ls))
    thr_c = max(cfg.color_k * sig_c, cfg.chroma_min)
    thr_v = max(cfg.color_k * sig_v, cfg.value_min)
    chroma_score = chroma * np.float32(1.0 / thr_c)
    value_score = logv * np.float32(1.0 / thr_v)
    # optical blur spills an object's light into the background pixel next to it: a large
    # change relative to the noise, but a small fraction of the object's own contrast. The
    # fraction alpha = |frame - background| / (its max over the neighbourhood) separates the
    # two; colour changes with alpha < alpha_min are spill, not object.
    if cfg.alpha_min > 0:
        dm = f - b
        m = np.sqrt((dm * dm).sum(axis=2))
        ref = cv2.dilate(m, np.ones((3, 3), np.uint8))
        changed = ((chroma_score > 1.0) | (value_score > 1.0)).astype(np.uint8)
        cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
        rim = (changed - cv2.erode(changed, cross)) > 0  # changed pixels touching unchanged
        spill = rim & (m < np.float32(cfg.alpha_min) * ref)
        chroma_score[spill] = np.minimum(chroma_score[spill], 0.99)
        value_score[spill] = np.minimum(value_score[spill], 0.99)
    t3 = time.perf_counter()
    timing["color"] = (t3 - t2) * 1000

    # ---- depth: smoothed difference against range-dependent noise; vanished depth -------
    both = (depth > 0) & (bgd > 0)
    if noise_b is None:
        noise_b, _ = measure_depth_noise(depth, bgd)
    b_eff = max(float(noise_b), cfg.depth_noise_b)
    diff = np.where(both, bgd - depth, np.float32(0.0)).astype(np.float32)
    k = 5
    num = cv2.boxFilter(diff, -1, (k, k), normalize=False)
    den = cv2.boxFilter(both.astype(np.float32), -1, (k, k), normalize=False)
    # a 5x5 median, not a mean: it smooths the noise as well but does not smear an object's
    # depth step into the background pixels next to it (holes count as 0 difference)
    mean_diff = cv2.medianBlur(diff, k)
    del num
    z = np.where(depth > 0, depth, bgd)
    # the smoothed difference has its noise reduced by sqrt(count); differences of two
    # frames have sqrt(2) times the single-frame noise
    sigma = (np.float32(cfg.depth_noise_a) + np.float32(b_eff) * z * z) * np.float32(np.sqrt(2.0))
    sigma = sigma * np.float32(1.25) / np.sqrt(np.maximum(den, np.float32(1.0)))
    # a steep surface (seen at a grazing angle) changes depth by its slope times any residual
    # misregistration: tolerate depth_slope_px pixels of it
    gx = cv2.Sobel(bgd, cv2.CV_32F, 1, 0, ksize=3) * np.float32(0.125)
    gy = cv2.Sobel(bgd, cv2.CV_32F, 0, 1, ksize=3) * np.float32(0.125)
    slope = cv2.blur(np.abs(gx) + np.abs(gy), (k, k))
    dthr = np.maximum(np.float32(cfg.depth_k) * sigma, np.float32(cfg.depth_min_m) * 0.5)
    dthr += slope * np.float32(cfg.depth_slope_px)
    depth_score = np.where(den >= 3, np.abs(mean_diff) / dthr, np.float32(0.0)).astype(np.float32)
    vanished = ((depth == 0) & (bgd > 0)).astype(np.float32)
    vfrac = cv2.blur(vanished, (5, 5))
    vanish_score = np.where(depth == 0, vfrac * np.float32(cfg.vanished_weight / 0.5), 0.0)
    t4 = time.perf_counter()
    timing["depth"] = (t4 - t3) * 1000

    score = np.maximum(np.maximum(chroma_score, value_score), np.maximum(depth_score, vanish_score))
    score = score.astype(np.float32)
    raw = score > 1.0
    mask = clean_mask(raw, cfg.open_px, cfg.close_px, int(cfg.min_component_frac * H * W))
    timing["mask"] = (time.perf_counter() - t4) * 1000
    stats = {
        "registered": ok,
        "ecc_cc": round(cc, 4),
        "shift_px": [round(float(warp[0, 2]), 2), round(float(warp[1, 2]), 2)],
        "gain": [round(float(g), 3) for g in gain],
        "chroma_sigma": round(sig_c, 5),
        "value_sigma": round(sig_v, 5),
        "depth_noise_b": round(float(noise_b), 6),
        "pixels": int(mask.sum()),
    }
    if note:
        stats["note"] = note
    return Result2D(
        mask, score, chroma_score.astype(np.float32), depth_score, value_score.astype(np.float32),
        warp, ok, stats, timing,
    )  # fmt: skip


__all__ = ["Result2D", "pipeline2d", "register_ecc", "measure_depth_noise"]
