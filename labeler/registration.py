"""registration: where the background frame lies on the object frame of the same viewpoint.

ECC (cv2.findTransformECC) coarse to fine on a small pyramid (160 -> 320 px wide by
default), background warped onto the frame. ECC maximises a zero-mean normalised
correlation, so a global gain/offset change of the exposure does not disturb it. A full
tote leaves little of the background unchanged: the fit is then taken where nothing
changed (by colour, by depth), and the edges of the surfaces whose depth did not change
say whether the warp is right (edge_peak). `register` is the labeler's step; the rest are
its parts.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from labeler.config import LabelerConfig, Pipeline2DConfig
from labeler.depth_noise import unchanged_depth
from labeler.pipeline2d import median, robust_spread
from robot_io.types import RGBDFrame

MOTIONS = {
    "translation": cv2.MOTION_TRANSLATION,
    "euclidean": cv2.MOTION_EUCLIDEAN,
    "affine": cv2.MOTION_AFFINE,
}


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
    f, b = _registered_at(frame_gray, bg_gray, warp, resized)
    fn, bn = _robust_normalized(f), _robust_normalized(b)
    d = np.abs(fn - bn)
    m = unchanged_mask(d, change_threshold(fn, bn, d))
    if int(np.count_nonzero(m)) / m.size < 0.2:
        return 0.0
    return _fit_over(f, b, m)


def _registered_at(
    frame_gray: np.ndarray,
    bg_gray: np.ndarray,
    warp: np.ndarray,
    resized: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
    width: int = 160,
) -> tuple[np.ndarray, np.ndarray]:
    """The frame and the background warped onto it, both at `width` px wide (at most the
    frame's; float32); resized: the two images already at that width, by width."""
    H, W = frame_gray.shape
    w = min(width, W)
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
    f, b = _registered_at(frame_gray, bg_gray, warp)
    m = cv2.resize(same.astype(np.float32), f.shape[::-1], interpolation=cv2.INTER_AREA) > 0.999
    if int(np.count_nonzero(m)) < 0.1 * m.size:
        return 0.0
    return _fit_over(f, b, m)


# edge_peak: the width the edges are compared at, and the reach of the shifts tried there
# (4 px at 320 = 8 px at 640); the warp is confirmed when the edges' correlation there is at
# least EDGE_PEAK_MIN (half the edge energy of the unchanged surfaces lines up: the right
# pose gave 0.56-0.88 on the real ARC pair in 18 framings and 0.91-0.99 in the simulator, the
# background of another viewpoint, 6-27 cm away, at most 0.43) and EDGE_PEAK_MARGIN times
# that of every shift of 2 px or more there (4 px at 640; a surface whose edges run along
# one direction correlates as well shifted along it: that direction is not pinned down)
EDGE_PEAK_WIDTH, EDGE_PEAK_REACH = 320, 4
EDGE_PEAK_MIN, EDGE_PEAK_MARGIN = 0.5, 1.03


@dataclass
class EdgePeak:
    """edge_peak's verdict: the edges' correlation at the warp and at the best other shift."""

    at_warp: float
    elsewhere: float  # the best of the shifts `elsewhere_px` or more off the warp
    elsewhere_px: float  # full-resolution px: 2 px at the compared width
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
    R = EDGE_PEAK_REACH
    f, b = _registered_at(frame_gray, bg_gray, warp, width=EDGE_PEAK_WIDTH)
    h, w = f.shape
    if h <= 4 * R or w <= 4 * R:
        return None
    W = frame_gray.shape[1]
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
        2.0 * W / w,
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


Registration = tuple[np.ndarray, float, bool, str]  # warp (2, 3), correlation, ok, note


def register(frame: RGBDFrame, background: RGBDFrame, cfg: LabelerConfig) -> Registration:
    """label_frame's step 2: ECC registration, background(W x) ~ frame(x). Its fit is the
    better of register_ecc's and the fit over the surfaces whose depth did not change (a
    full tote leaves the colour alone no good guess at those: its fit fell to 0.6-0.7 on a
    real pair whose labels were right, at a 10-20 % brighter exposure or with a thing
    placed outside the tote, and the frame was rejected). When both stay low, the warp is
    still trusted (the fit taken as registration_full) if the edges of those surfaces line
    up best at it (edge_peak): a full tote cut to narrower columns leaves mostly plain
    walls, whose shading the pixel correlations follow and its edges do not."""
    fg, bg = gray(frame.color), gray(background.color)
    warp, fit, ok, note = register_ecc(fg, bg, cfg.pipeline2d)
    if ok and fit >= cfg.quality.registration_full:
        return warp, fit, ok, note  # fit enough not to lower the frame's quality
    same = unchanged_depth(frame.depth, background.depth)
    if same is None:
        return warp, fit, ok, note
    if not ok:
        # ECC found nothing that holds (a full tote leaves it little of the background):
        # the arm's pose (no warp) stands when it explains the surfaces whose depth did not
        # change, as register_ecc lets it explain the pixels whose colour did not
        eye = np.eye(2, 3, dtype=np.float32)
        by_depth = fit_on_unchanged_depth(fg, bg, eye, same)
        if by_depth < cfg.quality.registration_full:
            # (a shadow over part of the view lowers every pixel correlation, the edges stay)
            edges = edge_peak(fg, bg, eye, same)
            if edges is not None and edges.confirmed:
                return eye, cfg.quality.registration_full, True, f"{note}; {_edges_note(edges)}"
        if by_depth >= cfg.pipeline2d.ecc_min_cc:
            return eye, by_depth, True, f"{note}; no warp explains the unchanged depth"
        return warp, fit, ok, note
    by_depth = fit_on_unchanged_depth(fg, bg, warp, same)
    if by_depth > fit:
        fit = by_depth
        note = "; ".join(x for x in (note, "fit where the depth did not change") if x)
    if fit < cfg.quality.registration_full:
        edges = edge_peak(fg, bg, warp, same)
        if edges is not None and edges.confirmed:
            fit = cfg.quality.registration_full
            note = "; ".join(x for x in (note, _edges_note(edges)) if x)
    return warp, fit, ok, note


def _edges_note(edges: EdgePeak) -> str:
    return (
        f"the edges where the depth did not change line up best at this warp (correlation "
        f"{edges.at_warp:.2f} there, at most {edges.elsewhere:.2f} {edges.elsewhere_px:.0f} px "
        "or more off it)"
    )


def registration_says_moved(registration: Registration, cfg: LabelerConfig) -> bool:
    """A large (or failed) image registration shift: the background moved."""
    warp, _, ok, _ = registration
    shift = float(np.hypot(warp[0, 2], warp[1, 2]))
    return not ok or shift > cfg.pipeline3d.icp_trigger_shift_px
