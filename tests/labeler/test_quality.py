"""The quality score's 2D factors hear 2D only where it had a background to compare with."""

from __future__ import annotations

import numpy as np

from labeler.config import QualityConfig
from labeler.pipeline2d import Result2D
from labeler.pipeline3d import Result3D
from labeler.quality import score_frame


def _results(H: int = 40, W: int = 40) -> tuple[np.ndarray, Result2D, Result3D]:
    mask = np.zeros((H, W), bool)
    mask[10:30, 10:30] = True  # an object that 3D is sure of
    z = np.zeros((H, W), np.float32)
    r3 = Result3D(mask.copy(), np.where(mask, 2.0, -1.0).astype(np.float32), np.ones((H, W), bool),
                  np.where(mask, 0.05, 0.0).astype(np.float32), np.eye(4))  # fmt: skip
    score = np.where(mask, 3.0, 0.0).astype(np.float32)  # 2D sees it too
    r2 = Result2D(mask.copy(), score, score.copy(), score.copy(), z.copy(), np.eye(2, 3), True,
                  {"ecc_cc": 0.99})  # fmt: skip
    return mask, r2, r3


def test_silenced_pixels_neither_agree_nor_disagree():
    mask, r2, r3 = _results()
    confidence = np.where(mask, 255, 0).astype(np.uint8)
    cfg = QualityConfig()
    q, _, f = score_frame(mask, confidence, r2, r3, cfg, 1)
    assert f["factors"]["agreement"] == 1.0 and q > 0.9
    lower = np.zeros_like(mask)
    lower[18:30, :] = True  # no background there: 60 % of the object, as a re-projection leaves it
    r2.silence(lower)
    q, reason, f = score_frame(mask, confidence, r2, r3, cfg, 1)
    assert f["factors"]["agreement"] == 1.0 and f["factors"]["support"] == 1.0, f
    assert q > 0.9, reason
