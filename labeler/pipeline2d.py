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
from labeler.projector_shadows import projector_shadow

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
    glob: Any = None
    # (H, W) bool: the frame's depth lies farther than the background's (by more than its
    # threshold): a reading through or off something (transparent, specular), not a surface
    behind: np.ndarray | None = None
    # (H, W) bool: the frame is darker than the background there (a shadow only darkens)
    darker: np.ndarray | None = None
    # (H, W) bool: the frame lost the depth the background had there (no IR return)
    vanished: np.ndarray | None = None
    # (H, W) bool: pixels silence() took the 2D evidence from (no background to compare with)
    silenced: np.ndarray | None = None

    def silence(self, where: np.ndarray) -> None:
        """No 2D evidence at these (H, W) pixels (the background frame did not see them)."""
        self.silenced = where if self.silenced is None else self.silenced | where
        self.mask &= ~where
        if self.behind is not None:
            self.behind &= ~where
        for a in (self.score, self.chroma_score, self.depth_score, self.value_score):
            a[where] = 0.0
        self.stats["silenced_px"] = int(where.sum())


def median(x: np.ndarray, overwrite: bool = False) -> float:
    """float(np.median(x)), to the bit, with one selection: np.median selects its two middle
    values and the maximum (for its NaN check) at once, several times slower on samples
    with many ties (~175 against ~25 us on 19k values). overwrite: x may be reordered."""
    p = np.ravel(x) if overwrite else np.array(x).ravel()
    n = p.size
    if n == 0:
        return float(np.median(p))  # NaN and its warning, as np.median gives
    h = n // 2
    p.partition(h)
    # p[:h] are the h smallest (in any order): the lower middle value is their maximum
    pair = p[h : h + 1] if n % 2 else np.array([p[:h].max(), p[h]], p.dtype)
    if np.isnan(p[h:].max()):  # NaNs sort last: np.median's answer is NaN
        return float("nan")
    s = np.add.reduce(pair)  # np.mean of the middle value(s), as np.median takes it
    return float(s.dtype.type(s / np.intp(pair.size)))


def gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def register_ecc(
    frame_gray: np.ndarray, bg_gray: np.ndarray, cfg: Pipeline2DConfig
) -> tuple[np.ndarray, float, bool, str]:
    """(2, 3) warp W with bg(W x) ~ frame(x) at full resolution, its fit (ECC's correlation,
    or `unchanged_fit` where nothing changed relative to what the noise allows, whichever is
    higher), ok, and a note. Coarse to fine over cfg.ecc_levels (image widths).

    Robust to what was placed: when the correlation over the whole image is low (a full
    tote does not correlate with the empty one), the pixels that changed are masked out and
    ECC runs again on the rest (the note says so)."""
    H, W = frame_gray.shape
    warp = np.eye(2, 3, dtype=np.float32)
    motion = MOTIONS.get(cfg.ecc_motion)
    if motion is None:
        raise ValueError(f"ecc_motion must be one of {sorted(MOTIONS)}, got {cfg.ecc_motion!r}")
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, cfg.ecc_iterations, cfg.ecc_eps)
    prev_w = None
    cc = 0.0
    levels = list(cfg.ecc_levels)
    mask = None  # (h, w) uint8 at the current level: the unchanged pixels ECC may use
    note = ""
    resized: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # by width, for unchanged_fit
    for li, width in enumerate(levels):
        width = min(int(width), W)
        if li > 0:
            # finer levels only polish what the coarser ones found (an iteration at 320 px
            # costs as much as a whole solve at 160 px), and only when there is a motion
            # worth polishing: under ecc_polish_px at full resolution the warp stays
            full = W / prev_w if prev_w else 1.0
            motion_px = max(
                float(np.hypot(warp[0, 2], warp[1, 2])) * full,
                float(np.abs(warp[:, :2] - np.eye(2, dtype=np.float32)).max()) * W,
            )
            if motion_px < cfg.ecc_polish_px:
                break
            criteria = (
                cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                cfg.ecc_fine_iterations,
                cfg.ecc_eps,
            )
        height = max(int(round(H * width / W)), 8)
        if prev_w is not None:
            warp[:, 2] *= width / prev_w
        f = cv2.resize(frame_gray, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
        b = cv2.resize(bg_gray, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
        resized[width] = (f, b)
        if mask is not None and mask.shape != f.shape:
            mask = cv2.resize(mask, (width, height), interpolation=cv2.INTER_NEAREST)
        try:
            cc, warp = cv2.findTransformECC(f, b, warp, motion, criteria, mask, cfg.ecc_gauss)
        except cv2.error:
            if li > 0 or mask is not None:
                return (
                    np.eye(2, 3, dtype=np.float32),
                    0.0,
                    False,
                    f"ECC did not converge at {width} px",
                )
            cc = 0.0
        prev_w = width
        if li == 0 and cc < cfg.ecc_min_cc:
            masked = _masked_ecc(f, b, motion, criteria, cfg)
            if masked is None:
                break
            cc, warp, mask = masked
            note = f"registered on the {int(mask.mean() * 100)} % of the image that did not change"
            if not np.any(warp != np.eye(2, 3, dtype=np.float32)):
                break
            continue
        if li == 0 and not _improves(f, b, warp):
            # ECC maximises a correlation over the whole image, which a large placed object
            # can pull off, and finds noise-level motions when there is none: keep a warp
            # only if it lowers the median residual (robust to the object) of no warp
            warp = np.eye(2, 3, dtype=np.float32)
            break
    if prev_w is not None:
        warp[:, 2] *= W / prev_w
    shift = float(np.hypot(warp[0, 2], warp[1, 2]))
    lin = warp[:, :2] - np.eye(2, dtype=np.float32)
    corner = float(np.abs(lin).max() * max(H, W))
    failure = None
    if shift > cfg.ecc_max_shift_px or corner > cfg.ecc_max_shift_px:
        failure = f"ECC shift {shift:.1f} px too large"
    elif cc < cfg.ecc_min_cc:
        failure = f"ECC correlation {cc:.2f} too low"
    eye = np.eye(2, 3, dtype=np.float32)
    if failure is None:
        # the better of ECC's own correlation (which a large object pulls down) and the fit
        # where nothing changed (which a real sensor's correlated noise pulls down)
        fit = max(float(cc), unchanged_fit(frame_gray, bg_gray, warp, resized))
        return warp.astype(np.float32), fit, True, note
    # a plain background (an empty tote's floor) gives ECC little to hold on to, and a large
    # object pulls it off: the arm's pose (no warp) is kept when it explains the pixels that
    # did not change as well as the sensor's noise allows
    fit = unchanged_fit(frame_gray, bg_gray, eye, resized)
    if fit >= cfg.ecc_min_cc:
        return eye, fit, True, f"{failure}; no warp explains the unchanged pixels"
    return eye, fit, False, failure


def unchanged_fit(
    frame_gray: np.ndarray,
    bg_gray: np.ndarray,
    warp: np.ndarray,
    resized: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> float:
    """How well the registered background frame explains the frame where nothing changed:
    the correlation over the pixels that differ by less than 3 robust spreads (the changed
    regions grown by 3 % of the width), divided by the correlation the sensor's noise allows
    on that much texture (a plain floor correlates poorly even when perfectly aligned).
    At 160 px wide; 0 when less than 20 % of the image is unchanged. resized: the two images
    already resized as here (float32), by width (register_ecc's pyramid level)."""
    f, b = _registered_at_160(frame_gray, bg_gray, warp, resized)
    fn, bn = _robust_normalized(f), _robust_normalized(b)
    d = np.abs(fn - bn)
    m = unchanged_mask(d, change_threshold(fn, bn, d))
    if int(np.count_nonzero(m)) / m.size < 0.2:
        return 0.0
    return _fit_over(f, b, m)


def _registered_at_160(
    frame_gray: np.ndarray,
    bg_gray: np.ndarray,
    warp: np.ndarray,
    resized: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The frame and the background warped onto it, both at 160 px wide (float32); resized:
    the two images already at that width, by width."""
    H, W = frame_gray.shape
    w = min(160, W)
    h = max(int(round(H * w / W)), 8)
    if resized is not None and w in resized:
        f, b = resized[w]
    else:
        f = cv2.resize(frame_gray, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
        b = cv2.resize(bg_gray, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    M = np.asarray(warp, np.float32).copy()
    M[:, 2] *= w / W
    b = cv2.warpAffine(b, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                       borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    return f, b


def _fit_over(f: np.ndarray, b: np.ndarray, m: np.ndarray) -> float:
    """The correlation of two (h, w) float32 images over the pixels `m`, divided by the
    correlation the sensor's noise allows on that much texture (at most 1)."""
    fm, bm = f[m], b[m]
    a, c = fm - fm.mean(), bm - bm.mean()
    va, vc = float((a * a).mean()), float((c * c).mean())
    cc = float((a * c).mean()) / max(np.sqrt(va * vc), 1e-9)
    na, nc = noise_sigma(f, m) ** 2, noise_sigma(b, m) ** 2
    signal = max(vc - nc, 1e-6)
    ceiling = signal / np.sqrt((signal + na) * (signal + nc))
    return float(min(cc / max(ceiling, 1e-3), 1.0))


def fit_on_unchanged_depth(
    frame_gray: np.ndarray, bg_gray: np.ndarray, warp: np.ndarray, same: np.ndarray
) -> float:
    """unchanged_fit over the surfaces whose depth did not change (`same`, (H, W) bool, see
    labeler.depth_noise.unchanged_depth) instead of the colour's guess at them: the pixels
    that changed are told from the noise by depth, which a full tote does not confuse (its
    items fill most of the view, a neighbouring tote appears, the world outside changes:
    the colour's robust spread then takes part of that for noise). At 160 px wide, over the
    pixels all of whose full-resolution pixels are in `same`; 0 when they are under 10 % of
    the image."""
    f, b = _registered_at_160(frame_gray, bg_gray, warp)
    m = cv2.resize(same.astype(np.float32), f.shape[::-1], interpolation=cv2.INTER_AREA) > 0.999
    if int(np.count_nonzero(m)) < 0.1 * m.size:
        return 0.0
    return _fit_over(f, b, m)


# edge_peak: the width the edges are compared at, and the reach of the shifts tried there
# (4 px at 320 = 8 px at 640); the warp is confirmed when the edges' correlation there is at
# least EDGE_PEAK_MIN (half the edge energy of the unchanged surfaces lines up: the right
# pose gave 0.57-0.89 on the real ARC pair in 18 framings and 0.96-0.99 in the simulator, a
# background of the neighbouring viewpoint, 6-25 cm away, at most 0.43) and EDGE_PEAK_MARGIN
# times that of every shift of 2 px or more there (a surface whose edges run along one
# direction correlates as well shifted along it: that direction is not pinned down)
EDGE_PEAK_WIDTH, EDGE_PEAK_REACH = 320, 4
EDGE_PEAK_MIN, EDGE_PEAK_MARGIN = 0.5, 1.03


@dataclass
class EdgePeak:
    """edge_peak's verdict: the edges' correlation at the warp and at the best other shift."""

    at_warp: float
    elsewhere: float
    # where the edges line up best: the background's content this far (x, y; full-resolution
    # px) right and down of where the warp puts it; (0, 0) at the warp
    best_shift_px: tuple[float, float]

    @property
    def confirmed(self) -> bool:
        return (
            self.best_shift_px == (0.0, 0.0)
            and self.at_warp >= EDGE_PEAK_MIN
            and self.at_warp >= EDGE_PEAK_MARGIN * self.elsewhere
        )


def edge_peak(
    frame_gray: np.ndarray, bg_gray: np.ndarray, warp: np.ndarray, same: np.ndarray
) -> EdgePeak | None:
    """Whether the edges of the surfaces whose depth did not change (`same`, see
    labeler.depth_noise.unchanged_depth) line up best at `warp`: the correlation of the
    two images' gradient vectors over those surfaces, at the warp and at every other shift
    within EDGE_PEAK_REACH. The correlations over the pixels (unchanged_fit,
    fit_on_unchanged_depth) count every pixel alike, and a full tote leaves mostly plain
    walls unchanged, whose shading a lamp or a reflection moves: on the real ARC pair cut
    to narrower columns they fell to 0.56-0.73 at the right pose, the 2 px a colour
    correlation cannot tell apart. The edges (the tote's rim, its corners, the floor
    outside) move with the view alone: a sharp peak at the warp is what a wrong one lacks.
    None when under 5 % of the image is unchanged at the compared width."""
    H, W = frame_gray.shape
    w = min(EDGE_PEAK_WIDTH, W)
    h = max(int(round(H * w / W)), 8)
    R = EDGE_PEAK_REACH
    if h <= 4 * R or w <= 4 * R:
        return None
    f = cv2.resize(frame_gray, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    b = cv2.resize(bg_gray, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    M = np.asarray(warp, np.float32).copy()
    M[:, 2] *= w / W
    b = cv2.warpAffine(b, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                       borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    m = cv2.resize(same.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.5
    inner = m[R:-R, R:-R].astype(np.float32)  # every shift within R keeps these in the image
    if float(inner.mean()) < 0.05:
        return None
    fx, fy = (cv2.Sobel(f, cv2.CV_32F, *d) for d in ((1, 0), (0, 1)))
    bx, by = (cv2.Sobel(b, cv2.CV_32F, *d) for d in ((1, 0), (0, 1)))
    tx, ty = fx[R:-R, R:-R] * inner, fy[R:-R, R:-R] * inner
    # every shift at once: (2R + 1, 2R + 1) sums over the unchanged pixels, [R, R] at the warp
    dot = cv2.matchTemplate(bx, tx, cv2.TM_CCORR) + cv2.matchTemplate(by, ty, cv2.TM_CCORR)
    energy_b = cv2.matchTemplate(bx * bx + by * by, inner, cv2.TM_CCORR)
    energy_f = float((tx * tx + ty * ty).sum())
    cc = dot / np.sqrt(np.maximum(energy_b * energy_f, 1e-12))
    iy, ix = np.unravel_index(int(np.argmax(cc)), cc.shape)
    ring = np.ones_like(cc, bool)
    ring[R - 1 : R + 2, R - 1 : R + 2] = False  # the shifts of 2 px or more (at width w)
    return EdgePeak(
        round(float(cc[R, R]), 4),
        round(float(cc[ring].max()), 4),
        (float(ix - R) * W / w, float(iy - R) * W / w),
    )


def change_threshold(fn: np.ndarray, bn: np.ndarray, d: np.ndarray) -> float:
    """3 robust spreads of the difference d = |fn - bn| of two normalised images; 3 x their
    combined noise when that spread is 0 (most pixels exactly equal: a rendered scene)."""
    spread = robust_sigma(d.ravel())
    if spread > 0:
        return 3.0 * spread
    return 3.0 * float(np.hypot(noise_sigma(fn), noise_sigma(bn)))


def unchanged_mask(diff: np.ndarray, tau: float) -> np.ndarray:
    """(h, w) bool pixels away from any change: |diff| above tau, grown by 3 % of the
    width."""
    w = diff.shape[1]
    changed = (diff > tau).astype(np.uint8)
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (max(w // 32, 1) * 2 + 1,) * 2)
    return cv2.dilate(changed, grow) == 0


def noise_sigma(img: np.ndarray, where: np.ndarray | None = None) -> float:
    """The image noise's standard deviation (Immerkaer 1996: the mean absolute response of
    a Laplacian difference kernel that cancels linear texture), over `where` (bool)."""
    k = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    r = np.abs(cv2.filter2D(img.astype(np.float32), -1, k, borderType=cv2.BORDER_REFLECT))
    r = r[1:-1, 1:-1] if where is None else r[1:-1, 1:-1][where[1:-1, 1:-1]]
    return float(np.sqrt(np.pi / 2.0) * r.mean() / 6.0) if r.size else 0.0


def _masked_ecc(
    f: np.ndarray, b: np.ndarray, motion: int, criteria: tuple, cfg: Pipeline2DConfig
) -> tuple[float, np.ndarray, np.ndarray] | None:
    """Registration of a frame whose content changed a lot, at one pyramid level: ECC on
    the pixels that did not change at no warp (normalised intensity difference under 3
    robust spreads; the changed regions grown by 3 % of the width), and the warp kept only if
    it explains more pixels than no warp does (a large change pulls ECC off). Returns (the
    correlation over the unchanged pixels, the warp, their (h, w) uint8 mask), or None when
    too little is left unchanged (< 20 % of the image)."""
    fn = (f - f.mean()) / max(float(f.std()), 1e-3)
    bn = (b - b.mean()) / max(float(b.std()), 1e-3)
    h, w = f.shape
    d0 = np.abs(fn - bn)
    tau = 3.0 * robust_sigma(d0.ravel())
    mask = unchanged_mask(d0, tau).astype(np.uint8)
    if mask.mean() < 0.2:
        return None
    eye = np.eye(2, 3, dtype=np.float32)
    warp = eye
    try:
        _, found = cv2.findTransformECC(f, b, eye.copy(), motion, criteria, mask, cfg.ecc_gauss)
        inner = (slice(h // 16, h - h // 16), slice(w // 16, w - w // 16))
        moved = cv2.warpAffine(bn, found, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        explained = int((np.abs(fn - moved)[inner] < tau).sum())
        if explained > 1.02 * int((d0[inner] < tau).sum()):
            warp = found
    except cv2.error:
        pass
    moved = cv2.warpAffine(bn, warp, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    m = mask > 0
    a, c = fn[m] - fn[m].mean(), moved[m] - moved[m].mean()
    cc = float((a * c).sum() / max(np.sqrt((a * a).sum() * (c * c).sum()), 1e-9))
    return cc, warp, mask


def _improves(f: np.ndarray, b: np.ndarray, warp: np.ndarray) -> bool:
    """Whether warping b by `warp` explains the frame better than no warp: it lowers the
    median |f - b| of normalised intensities and leaves more pixels within 3 robust
    spreads of it (a tone change or a large object can pull the median alone)."""
    fn = (f - f.mean()) / max(float(f.std()), 1e-3)
    bn = (b - b.mean()) / max(float(b.std()), 1e-3)
    h, w = fn.shape
    inner = (slice(h // 16, h - h // 16), slice(w // 16, w - w // 16))
    warped = cv2.warpAffine(bn, warp, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    d0, d1 = np.abs(fn - bn)[inner], np.abs(fn - warped)[inner]
    if median(d1) >= median(d0):
        return False
    tau = 3.0 * robust_sigma(d0.ravel())
    return int(np.count_nonzero(d1 < tau)) > int(np.count_nonzero(d0 < tau))


def _robust_normalized(img: np.ndarray) -> np.ndarray:
    """(img - median) / (1.4826 MAD): the scale of the image's majority (its background)."""
    c = median(img)
    mad = 1.4826 * median(np.abs(img - c), overwrite=True)
    return (img - c) / max(mad, 1e-3)


def robust_sigma(x: np.ndarray, k: float = 3.0, iterations: int = 5) -> float:
    """Spread of the unchanged part of a non-negative difference sample; see robust_spread."""
    return robust_spread(np.abs(np.asarray(x, np.float32)), k, iterations, centered=False)[1]


def robust_spread(
    x: np.ndarray, k: float = 3.0, iterations: int = 5, centered: bool = True
) -> tuple[float, float]:
    """(center, sigma) of the unchanged part of a sample that changed regions contaminate
    heavily (a full tote: most pixels changed). Starts from the median and the MAD of all
    values and re-estimates both from the values within k sigma (sigma clipping): the noise
    stays, the changes far above it go. centered=False: the center is 0 (a magnitude)."""
    x = np.asarray(x, np.float32).ravel()
    if x.size == 0:
        return 0.0, 0.0
    c = median(x) if centered else 0.0
    s = 1.4826 * median(np.abs(x - c), overwrite=True)
    for _ in range(iterations):
        if s <= 0:
            break
        inl = x[np.abs(x - c) < k * s]
        if inl.size < 50:
            break
        # (the selection reorders inl, which does not change its median)
        c_new = median(inl, overwrite=True) if centered else 0.0
        s_new = 1.4826 * median(np.abs(inl - c_new), overwrite=True)
        done = abs(s_new - s) < 1e-3 * s
        c, s = c_new, s_new
        if done:
            break
    return c, s


def depth_edges(depth: np.ndarray, grow: int) -> np.ndarray:
    """(H, W) bool: pixels within `grow` px of a depth discontinuity of `depth` (a jump of
    more than 1 cm + 2 % of the range across a 3 x 3 neighbourhood, or to no return)."""
    near = cv2.erode(np.where(depth > 0, depth, np.float32(1e3)), np.ones((3, 3), np.uint8))
    far = cv2.dilate(depth, np.ones((3, 3), np.uint8))
    edge = (far - near) > np.float32(0.01) + np.float32(0.02) * far
    edge &= depth > 0
    if grow > 0:
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((2 * grow + 1,) * 2, np.uint8)) > 0
    return edge


# the 5x5 median of depth noise independent from pixel to pixel has a quarter of its spread
# (1.25 / sqrt(25)); noise correlated over more than the window keeps up to all of it
MEDIAN_IID_REDUCTION = 0.25


def median_noise_factor(
    diff: np.ndarray, med: np.ndarray, den: np.ndarray, z: np.ndarray, calm: np.ndarray
) -> float:
    """How many times more depth noise the view's 5x5 median keeps than noise independent
    from pixel to pixel would (>= 1): the robust spread of the median of the frame -
    background depth difference over that of the difference itself (both / z^2), against
    MEDIAN_IID_REDUCTION; on every 4th pixel whose window is all valid and whose colour did
    not change (`calm`: the background; the objects of a full tote are most of the view
    and would measure their own shape). 1 for the simulator's independent noise; ~3 for a
    stereo sensor's noise, which is correlated over blobs wider than the window and which
    the median does not average out."""
    sub = (slice(2, None, 4), slice(2, None, 4))
    full = (den[sub] >= 24.5) & calm[sub]
    if np.count_nonzero(full) < 200:
        return 1.0
    w = np.float32(1.0) / np.square(z[sub][full])
    spread = robust_spread(diff[sub][full] * w)[1]
    if spread <= 0:
        return 1.0
    kept = robust_spread(med[sub][full] * w)[1] / spread
    return max(1.0, kept / MEDIAN_IID_REDUCTION)


# the share of a view whose depth did not change (the background in both frames) that is
# enough to measure the colour statistics on: under it they are measured on every pixel
STILL_MIN_SHARE = 0.1


@dataclass
class Global2D:
    """Frame-wide photometric statistics, measured once (on the coarse pass) and reused on
    crops: per-channel gain, median log-brightness offset, colour thresholds, depth noise."""

    gain: np.ndarray
    lmed: float
    thr_c: float
    thr_v: float
    noise_b: float
    sig_c: float = 0.0
    sig_v: float = 0.0
    median_factor: float = 1.0  # median_noise_factor of the whole view


def warp_background(
    bg_color: np.ndarray, bg_depth: np.ndarray, M: np.ndarray | None, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Background resampled onto the view: view pixel x shows background pixel M x (M: (2, 3)
    view -> background-image pixels; None = same pixels, same size)."""
    if M is None:
        return bg_color, bg_depth
    W, H = size
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    bgc = cv2.warpAffine(bg_color, M, (W, H), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    bgd = cv2.warpAffine(
        bg_depth, M, (W, H), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT, borderValue=0,
    )  # fmt: skip
    return bgc, bgd


def _channels(img: np.ndarray, gain: np.ndarray | None = None) -> tuple[list, np.ndarray]:
    """float32 channels (gain-scaled) and their sum + 3."""
    f = img.astype(np.float32)
    ch = list(cv2.split(f))
    if gain is not None:
        ch = [c * np.float32(g) for c, g in zip(ch, gain, strict=True)]
    s = ch[0] + ch[1]
    s += ch[2]
    s += np.float32(3.0)
    return ch, s


def measure_gain(
    color: np.ndarray, bgc: np.ndarray, step: int = 4, known: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
    """Per-channel gain (median ratio frame / background) and the median log-brightness
    offset after it, on a pixel subsample (the object is a minority: medians ignore it);
    known: (H, W) bool pixels whose background colour is known (None: all)."""
    sub = (slice(1, None, step), slice(1, None, step))
    fc = cv2.split(np.ascontiguousarray(color[sub]).astype(np.float32))
    bc = cv2.split(np.ascontiguousarray(bgc[sub]).astype(np.float32))
    bmin = cv2.min(cv2.min(bc[0], bc[1]), bc[2])
    bmax = cv2.max(cv2.max(bc[0], bc[1]), bc[2])
    fmin = cv2.min(cv2.min(fc[0], fc[1]), fc[2])
    ok = (bmin > 12) & (fmin > 4) & (bmax < 250)
    if known is not None:
        ok &= known[sub]
    gain = np.ones(3, np.float32)
    if int(np.count_nonzero(ok)) > 100:
        gain = np.array(
            [median(f[ok] / b[ok], overwrite=True) for f, b in zip(fc, bc, strict=True)], np.float32
        )
    fs = fc[0] + fc[1] + fc[2] + 3.0
    bs = bc[0] * gain[0] + bc[1] * gain[1] + bc[2] * gain[2] + 3.0
    lratio = cv2.log(fs) - cv2.log(bs)
    return gain, median(lratio if known is None else lratio[known[sub]], overwrite=True)


def pipeline2d(
    color: np.ndarray,
    depth: np.ndarray,
    bg_color: np.ndarray,
    bg_depth: np.ndarray,
    cfg: Pipeline2DConfig,
    noise_b: float,
    M: np.ndarray | None = None,
    tolerance_px: int = 1,
    glob: Global2D | None = None,
    registration: dict[str, Any] | None = None,
    min_area: int | None = None,
    make_mask: bool = True,
    use_depth: bool = True,
    known: np.ndarray | None = None,
    projector: tuple[float, float, float] | None = None,
    noise_map: np.ndarray | None = None,
    still: np.ndarray | None = None,
) -> Result2D:
    """The 2D change of a view (a whole frame, a subsampled frame or a crop) against the
    background (resampled with M, see warp_background). `glob`: frame-wide statistics
    (measured on this view when None). use_depth: the depth cues (depth that changed, or
    vanished, against the background's), only when the background is the same sensor's
    frame: a background rendered from a model has the model's depth, which is the 3D
    pipeline's evidence (and that allows for the model's own misfit), and depth everywhere,
    where the sensor has holes. known: (H, W) bool pixels whose
    background colour is known (a rendered background's seen pixels; None: all): the
    frame-wide statistics are measured there only. projector: (offset_m, fx, cx) of the
    depth sensor's projector and of this view: new holes in its shadow of the frame's
    surfaces are not vanished depth (labeler.projector_shadows). noise_map: (H, W) b per
    pixel where regions are noisier than noise_b (labeler.depth_noise)."""
    timing: dict[str, float] = {}
    t1 = time.perf_counter()
    H, W = depth.shape
    bgc, bgd = warp_background(bg_color, bg_depth, M, (W, H))
    if not use_depth:
        bgd = np.zeros_like(bgd)  # no background depth: both depth cues stay silent
    t2 = time.perf_counter()
    timing["warp"] = (t2 - t1) * 1000
    measured = glob is None
    where = known
    if measured and still is not None:
        on = still if known is None else still & known
        if np.count_nonzero(on) >= STILL_MIN_SHARE * on.size:
            where = on
    if glob is None:
        gain, lmed = measure_gain(color, bgc, step=3 if color.shape[1] <= 320 else 6, known=where)
        glob = Global2D(gain, lmed, 1.0, 1.0, float(noise_b))

    # ---- colour: chromaticity and log brightness against the background's local range ----
    fch, fsum = _channels(color)
    bch, bsum = _channels(bgc, glob.gain)
    fi = np.float32(1.0) / fsum
    bi = np.float32(1.0) / bsum
    Ff = [fch[0] * fi, fch[1] * fi, cv2.log(fsum) - np.float32(glob.lmed)]
    Fb = [bch[0] * bi, bch[1] * bi, cv2.log(bsum)]
    r = max(int(tolerance_px), 0)
    d = []
    for a, c in zip(Ff, Fb, strict=True):
        if r > 0:
            kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
            hi = cv2.dilate(c, kernel)
            lo = cv2.erode(c, kernel)
            x = cv2.max(cv2.subtract(a, hi), cv2.subtract(lo, a))
            d.append(cv2.max(x, 0.0))
        else:
            d.append(cv2.absdiff(a, c))
    chroma = cv2.magnitude(d[0], d[1])
    # darker than the background (log brightness below it): what a shadow does; an object
    # seen through or shining adds light
    darker = Ff[2] < Fb[2]
    # chromaticity of dark pixels is noise: weight by the darker of the two brightnesses
    chroma *= cv2.min(cv2.min(fsum, bsum) * np.float32(1.0 / 120.0), 1.0)
    if measured:
        # thresholds: color_k robust spreads of this view's cues (a changed light raises them)
        sub = (slice(1, None, 4), slice(1, None, 4))
        cs, ls = chroma[sub], d[2][sub]
        if where is not None:
            cs, ls = cs[where[sub]], ls[where[sub]]
        glob.sig_c = robust_spread(cs)[1]
        glob.sig_v = robust_spread(ls)[1]
        glob.thr_c = max(cfg.color_k * glob.sig_c, cfg.chroma_min)
        glob.thr_v = max(cfg.color_k * glob.sig_v, cfg.value_min)
    chroma_score = chroma * np.float32(1.0 / glob.thr_c)
    value_score = d[2] * np.float32(1.0 / glob.thr_v)
    # optical blur spills an object's light into the background pixel next to it: a large
    # change relative to the noise, but a small fraction of the object's own contrast. The
    # fraction |frame - background| / (its max over the neighbourhood) separates the two on
    # the rim of a change region; there, colour changes below alpha_min of it are spill.
    if cfg.alpha_min > 0:
        m = cv2.magnitude(cv2.magnitude(fch[0] - bch[0], fch[1] - bch[1]), fch[2] - bch[2])
        ref = cv2.dilate(m, np.ones((3, 3), np.uint8))
        changed = ((chroma_score > 1.0) | (value_score > 1.0)).astype(np.uint8)
        cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
        rim = changed > cv2.erode(changed, cross)  # changed pixels touching unchanged
        spill = rim & (m < np.float32(cfg.alpha_min) * ref)
        if spill.any():
            np.minimum(chroma_score, 0.99, out=chroma_score, where=spill)
            np.minimum(value_score, 0.99, out=value_score, where=spill)
    t3 = time.perf_counter()
    timing["color"] = (t3 - t2) * 1000

    # ---- depth: median difference against range-dependent noise; vanished depth ---------
    fvalid = depth > 0
    bvalid = bgd > 0
    both = fvalid & bvalid
    b_eff = np.float32(max(float(glob.noise_b), cfg.depth_noise_b))
    if noise_map is not None:
        b_eff = np.maximum(noise_map, b_eff)
    diff = cv2.subtract(bgd, depth)
    diff[~both] = 0.0
    k = 5
    den = cv2.boxFilter(both.astype(np.float32), -1, (k, k), normalize=False)
    # a 5x5 median, not a mean: it smooths the noise as well but does not smear an object's
    # depth step into the background pixels next to it (holes count as 0 difference)
    med = cv2.medianBlur(diff, k)
    z = np.where(fvalid, depth, bgd)
    # noise of the median of differences of two frames: sqrt(2) * 1.25 / sqrt(count) sigma
    # for noise independent from pixel to pixel, times what the frame's noise measures
    # beyond that (median_noise_factor: a stereo sensor's noise is correlated over blobs),
    # on the whole view (a crop is mostly object: its statistics would measure the object)
    if measured:
        # calm: a colour change under half the floors. Not of the measured thresholds: a
        # full tote's items raise those, and the items' own shape then counted as noise
        # (the ARC pair cut by 3 rows measured a factor of 2.4 and lost every item)
        calm = (chroma < np.float32(0.5 * cfg.chroma_min)) & (
            d[2] < np.float32(0.5 * cfg.value_min)
        )
        glob.median_factor = median_noise_factor(diff, med, den, z, calm)
    sigma = (np.float32(cfg.depth_noise_a) + b_eff * z * z) * np.float32(
        np.sqrt(2.0) * 1.25 * glob.median_factor
    )
    sigma /= cv2.sqrt(cv2.max(den, 1.0))
    # a steep surface (seen at a grazing angle) changes depth by its slope times any residual
    # misregistration: tolerate depth_slope_px pixels of it
    gx = cv2.Sobel(bgd, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(bgd, cv2.CV_32F, 0, 1, ksize=3)
    slope = cv2.blur(cv2.absdiff(gx, 0) + cv2.absdiff(gy, 0), (k, k)) * np.float32(0.125)
    dthr = cv2.max(sigma * np.float32(cfg.depth_k), cfg.depth_min_m * 0.5)
    dthr += slope * np.float32(cfg.depth_slope_px)
    depth_score = cv2.absdiff(med, 0) / dthr
    depth_score[den < 3] = 0.0
    behind = (med < 0) & (depth_score > 1.0)
    vanished = (~fvalid & bvalid).astype(np.float32)
    vanish_score = cv2.blur(vanished, (5, 5)) * np.float32(cfg.vanished_weight / 0.5)
    vanish_score[fvalid] = 0.0
    # a sensor drops returns along depth edges (and where its projector casts shadows beside
    # them): a hole next to one of the background's edges is the edge's, not an object's
    vanish_score[depth_edges(bgd, 2)] = 0.0
    shadow_px = None
    if projector is not None and use_depth:
        shadow = projector_shadow(depth, bgd, projector[1], projector[2], projector[0])
        vanish_score[shadow] = 0.0
        shadow_px = int(shadow.sum())
    t4 = time.perf_counter()
    timing["depth"] = (t4 - t3) * 1000

    score = cv2.max(cv2.max(chroma_score, value_score), cv2.max(depth_score, vanish_score))
    raw = score > 1.0
    if min_area is None:
        min_area = int(cfg.min_component_frac * H * W)
    mask = clean_mask(raw, cfg.open_px, cfg.close_px, min_area) if make_mask else raw
    timing["mask"] = (time.perf_counter() - t4) * 1000
    reg = registration or {}
    stats = {
        "registered": bool(reg.get("registered", True)),
        "ecc_cc": round(float(reg.get("ecc_cc", 1.0)), 4),
        "shift_px": reg.get("shift_px", [0.0, 0.0]),
        "gain": [round(float(g), 3) for g in glob.gain],
        "chroma_threshold": round(glob.thr_c, 5),
        "value_threshold": round(glob.thr_v, 5),
        "depth_noise_b": round(float(glob.noise_b), 6),
        "median_noise_factor": round(float(glob.median_factor), 3),
        "pixels": int(np.count_nonzero(mask)),
    }
    if shadow_px is not None:  # the projector measured on the background pass, its shadow here
        stats["projector"] = {"offset_m": projector[0], "shadow_px": shadow_px}
    if reg.get("note"):
        stats["note"] = reg["note"]
    for key in ("compensated_motion", "unseen_px", "filled_from_model_px"):
        if key in reg:
            stats[key] = reg[key]
    warp = np.eye(2, 3, dtype=np.float32) if M is None else M
    result = Result2D(
        mask, score, chroma_score, depth_score, value_score, warp,
        bool(reg.get("registered", True)), stats, timing,
    )  # fmt: skip
    result.glob = glob
    result.behind = behind
    result.darker = darker
    result.vanished = vanish_score > 1.0
    return result


__all__ = ["Result2D", "Global2D", "pipeline2d", "register_ecc"]
