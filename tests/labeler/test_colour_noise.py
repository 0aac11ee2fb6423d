"""The colour statistics of a view (gain, chroma and brightness thresholds) measured where
the depth did not change against the background frame: a tote full of items would
otherwise measure its items and take their colour changes for noise."""

from __future__ import annotations

import cv2
import numpy as np

from labeler import pipeline2d
from labeler.label import label_frame
from robot_io.types import Intrinsics, RGBDFrame

H, W = 240, 320


def _pair(share: float, seed: int) -> tuple[RGBDFrame, RGBDFrame]:
    """An empty textured floor 0.6 m away and the same floor with boxes of random colours
    2-8 cm tall over `share` of the columns, each frame with its own sensor noise, the
    frame under a light whose tint varies over the view by a few percent (what sets the
    thresholds above their floors: the tolerance of a pixel absorbs the sensor's noise)."""
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.uniform(60, 190, (H, W, 3)).astype(np.float32), (0, 0), 3)
    K = Intrinsics(W, H, 300.0, 300.0, W / 2 - 0.5, H / 2 - 0.5)
    tint = cv2.GaussianBlur(rng.normal(0, 1, (H, W, 3)).astype(np.float32), (0, 0), 12)
    light = 1 + 0.2 * tint / tint.std()

    def noisy(color: np.ndarray, depth: np.ndarray) -> RGBDFrame:
        c = np.clip(color + rng.normal(0, 2.0, color.shape), 0, 255).astype(np.uint8)
        d = (depth + rng.normal(0, 0.003 * 0.36, depth.shape)).astype(np.float32)
        return RGBDFrame(c, d, K, np.eye(4))

    floor = np.full((H, W), 0.6, np.float32)
    color, depth = texture.copy(), floor.copy()
    x0 = 20
    while x0 < 20 + share * (W - 40):
        w = int(rng.integers(25, 45))
        color[20 : H - 20, x0 : x0 + w] = rng.uniform(20, 235, 3)
        depth[20 : H - 20, x0 : x0 + w] -= rng.uniform(0.02, 0.08)
        x0 += w + 2
    return noisy(color * light, depth), noisy(texture, floor)


def _thresholds(share: float) -> tuple[float, float]:
    frame, background = _pair(share, seed=5)
    label = label_frame(frame, background, None)  # 2D alone: no model, no poses
    s = label.stats["pipeline2d"]
    return s["chroma_threshold"], s["value_threshold"]


def test_a_full_view_keeps_the_thresholds_its_background_sets(monkeypatch):
    """Items over 85 % of the view: the thresholds stay within 25 % of those of a view with
    one item (10 %), as the light and the sensor are the same. Measured over every pixel
    (the depth's verdict not heard) the chroma threshold rises to several times that: the
    items' colours pass for noise."""
    c_one, v_one = _thresholds(0.1)
    c_full, v_full = _thresholds(0.85)
    assert c_full < 1.25 * c_one, (c_full, c_one)
    assert v_full < 1.25 * v_one, (v_full, v_one)
    monkeypatch.setattr(pipeline2d, "STILL_MIN_SHARE", 2.0)  # never enough still pixels
    c_all, v_all = _thresholds(0.85)
    assert c_all > 2 * c_one, (c_all, c_one)


def test_a_cue_mostly_within_the_backgrounds_range_keeps_its_spread():
    """A colour cue is 0 where the frame lies within the background's range around the
    pixel; a noisier sensor makes that most of a sample, a shadow over part of the view
    more or less of it. Its spread is that of the values that are not 0, whatever their
    share: robust_spread's clipping closes in on the zeros, 0 from half of the sample on
    (the thresholds fell to their floors), and below that it moves with their share (here
    +6, +15 and -21 % at 10, 20 and 30 % zeros)."""
    rng = np.random.default_rng(4)
    tail = np.abs(rng.normal(0, 0.05, 400)).astype(np.float32)
    sample = np.concatenate([np.zeros(600, np.float32), tail])
    assert pipeline2d.robust_spread(sample)[1] == 0.0
    assert abs(pipeline2d.cue_spread(sample) - pipeline2d.robust_spread(tail)[1]) < 1e-9
    assert pipeline2d.cue_spread(tail) == pipeline2d.robust_spread(tail)[1]
    assert pipeline2d.cue_spread(np.zeros(600, np.float32)) == 0.0
    tail = np.abs(rng.normal(0, 0.05, 1000)).astype(np.float32)
    spread = pipeline2d.robust_spread(tail)[1]
    for share in (0.1, 0.2, 0.3, 0.45):
        zeros = np.zeros(int(share / (1 - share) * tail.size), np.float32)
        assert pipeline2d.cue_spread(np.concatenate([zeros, tail])) == spread, share
