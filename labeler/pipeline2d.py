"""pipeline2d: difference the object frame against the background frame of the same
viewpoint (registered onto it: labeler.registration), colour and depth, with thresholds
that adapt to the measured noise and light.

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


def cue_spread(x: np.ndarray) -> float:
    """robust_spread's sigma of a colour cue's values that are not 0. A cue is 0 where the
    frame lies within the background's range around the pixel (tolerance_px), and those
    zeros take over the clipping: where they are over half of what it keeps, the spread
    fell to 0 (a noisier sensor's noise widens that range: the real ARC pair with noise of
    sd 4 added to both frames, 27 % zeros; the thresholds fell to their floors and the empty
    tote's walls were labeled), and below that it still moved with their share (the ARC
    pair with its right half in a shadow: 0.029 against 0.052 in the light, though the
    values above 0 spread alike, 0.049 and 0.061: the far wall in the light was labeled).
    The spread of all values when fewer than 50 are not 0."""
    moved = x[x > 0]
    return robust_spread(moved if moved.size >= 50 else x)[1]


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


# A depth sensor's range scale drifts with its temperature (a stereo or structured-light
# camera warming up between the passes): the same surfaces then read a share of their range
# nearer or farther in the frame. Differences within RANGE_DRIFT_MAX of the range (objects
# stand out by more) on RANGE_DRIFT_MIN_SHARE of the view or more measure that share.
RANGE_DRIFT_MAX = 0.03
RANGE_DRIFT_MIN_SHARE = 0.1


def range_drift(diff: np.ndarray, bgd: np.ndarray, both: np.ndarray) -> float:
    """The median of (background - frame depth) / background depth over the pixels with depth
    in both that differ by under RANGE_DRIFT_MAX of the range: how much nearer (> 0) the
    frame reads the surfaces that did not change, as a share of their range; 0 when those
    pixels are under RANGE_DRIFT_MIN_SHARE of the view. The ARC pair with the frame's depth
    scaled by 0.99: 0.0097 (as it is: 0.00017); the walls that read 6 mm nearer were
    labeled."""
    near = both & (cv2.absdiff(diff, 0) < np.float32(RANGE_DRIFT_MAX) * bgd)
    if int(np.count_nonzero(near)) < RANGE_DRIFT_MIN_SHARE * near.size:
        return 0.0
    return median(diff[near] / bgd[near], overwrite=True)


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
    crops: per-channel gain, median log-brightness offset, colour thresholds, depth noise,
    the drift of the depth's range scale."""

    gain: np.ndarray
    lmed: float
    thr_c: float
    thr_v: float
    noise_b: float
    sig_c: float = 0.0
    sig_v: float = 0.0
    median_factor: float = 1.0  # median_noise_factor of the whole view
    range_drift: float = 0.0  # range_drift of the whole view


def warp_background(
    bg_color: np.ndarray, bg_depth: np.ndarray, M: np.ndarray | None, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Background resampled onto the view: view pixel x shows background pixel M x (M: (2, 3)
    view -> background-image pixels; None = same pixels, same size)."""
    if M is None:
        return bg_color, bg_depth
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    bgc = cv2.warpAffine(bg_color, M, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
    return bgc, warp_depth(bg_depth, M, size)


def warp_depth(bg_depth: np.ndarray, M: np.ndarray | None, size: tuple[int, int]) -> np.ndarray:
    """warp_background's depth: nearest neighbour (a depth step is not blended), 0 (no
    depth) beyond the background image."""
    if M is None:
        return bg_depth
    return cv2.warpAffine(
        bg_depth, M, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT, borderValue=0,
    )  # fmt: skip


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
        glob.sig_c = cue_spread(cs)
        glob.sig_v = cue_spread(ls)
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
    if measured:
        glob.range_drift = range_drift(diff, bgd, both)
    if glob.range_drift != 0.0:
        diff -= np.float32(glob.range_drift) * bgd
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
        "range_drift": round(float(glob.range_drift), 5),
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


__all__ = ["Result2D", "Global2D", "pipeline2d"]
