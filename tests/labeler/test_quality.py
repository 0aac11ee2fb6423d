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


def _brightness_only(H: int = 60, W: int = 80):
    """A mask that only a brightness change supports, 3D silent: the 2D and 3D results."""
    mask = np.zeros((H, W), bool)
    mask[20:40, 20:50] = True
    z = np.zeros((H, W), np.float32)
    value = np.where(mask, 3.0, 0.0).astype(np.float32)
    r2 = Result2D(mask.copy(), value, z.copy(), z.copy(), value.copy(), np.eye(2, 3), True,
                  {"ecc_cc": 0.99})  # fmt: skip
    r3 = Result3D(np.zeros((H, W), bool), np.full((H, W), -1.0, np.float32),
                  np.ones((H, W), bool), z.copy(), np.eye(4))  # fmt: skip
    return mask, r2, r3


def test_a_mask_without_depth_is_not_judged_by_its_edge():
    """An object without an IR return (black foam) has depth only along its edge: those few
    pixels, which brightness alone supports, decided its support (0 for the black foam
    block of the local-shadow condition, labeled at IoU 0.97-0.98). A mask with depth
    that brightness alone supports is still suspect."""
    mask, r2, r3 = _brightness_only()
    r3.valid[mask] = False
    r3.valid[20, 20:50] = True  # a row of edge pixels with depth: 5 % of the mask
    confidence = np.where(mask, 255, 0).astype(np.uint8)
    _, reason, f = score_frame(mask, confidence, r2, r3, QualityConfig(), 1)
    assert f["factors"]["support"] == 1.0 and reason is None, f
    r3.valid[mask] = True  # the same mask with its depth there: brightness alone
    _, reason, f = score_frame(mask, confidence, r2, r3, QualityConfig(), 1)
    assert f["factors"]["support"] == 0.0 and "brightness change" in reason
