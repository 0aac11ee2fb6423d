"""Auto-exposure and auto white balance of the color camera, through its response curve.

A RealSense color camera runs auto-exposure and auto white balance by default: after the
operator puts an object in the bin (or walks past), the exposure settles somewhere else and
the white balance shifts, so the background pass and each round are taken with different
settings, and consecutive frames of a pass differ slightly while the loops hunt. The gains
act on the light reaching the sensor (linear), and the image is the camera's tone curve of
it, so the 8-bit result is not a linear gain: mid-tones scale more than highlights (which
roll off into the shoulder, then clip at 255), and a channel's change depends on its level.

Response: f(E) = (1 + c) e / (e + c), e = E^(1/2.2), c = SHOULDER; f(1) = 1, so the
simulator's rendered image is what this camera shows at the nominal setting, and a setting
(exposure gain g, white-balance gains (r, g, b)) maps a level x to
f(min(g * wb_c * f^-1(x), ...)) per channel: one 256-entry lookup table per frame.

Magnitudes (`strength` 1): per pass an exposure gain drawn log-uniformly in 0.8-1.25 (what
auto-exposure does when a bright or dark object enters a small bin view), white balance
red/blue gains 1 +- 0.06 in opposite directions (a few hundred kelvin) and a green/magenta
tint of +- 0.02; per frame a further +- 2 % exposure and +- 1 % white-balance jitter.
"""

from __future__ import annotations

import numpy as np

GAMMA = 2.2
SHOULDER = 1.0  # c in f(E) = (1 + c) e / (e + c): a soft roll-off of the highlights


def response(E: np.ndarray) -> np.ndarray:
    """The camera's tone curve: relative exposure E >= 0 -> level (1 at E = 1; the image
    clips what lies above)."""
    e = np.power(np.maximum(E, 0.0), 1.0 / GAMMA)
    return (1.0 + SHOULDER) * e / (e + SHOULDER)


def inverse_response(x: np.ndarray) -> np.ndarray:
    """E such that response(E) = x, for levels x in [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    e = SHOULDER * x / (1.0 + SHOULDER - x)
    return np.power(e, GAMMA)


def lut(gain: float, wb: tuple[float, float, float]) -> np.ndarray:
    """(256, 1, 3) uint8 per-channel table for cv2.LUT on an RGB image: the level each
    input level has at exposure `gain` and white-balance gains `wb` (R, G, B)."""
    x = np.arange(256, dtype=np.float64) / 255.0
    E = inverse_response(x)
    out = np.empty((256, 1, 3), np.uint8)
    for c in range(3):
        y = response(E * gain * wb[c])
        out[:, 0, c] = np.clip(np.rint(y * 255.0), 0, 255).astype(np.uint8)
    return out


def draw_pass_setting(rng: np.random.Generator, strength: float) -> tuple[float, np.ndarray]:
    """One pass's (exposure gain, (3,) white-balance gains) at `strength` (1 = the
    magnitudes of the module docstring)."""
    gain = float(np.exp(strength * rng.uniform(-np.log(1.25), np.log(1.25))))
    warm = strength * rng.uniform(-0.06, 0.06)
    tint = strength * rng.uniform(-0.02, 0.02)
    return gain, np.array([1.0 + warm, 1.0 + tint, 1.0 - warm])


def jitter(
    rng: np.random.Generator, strength: float, gain: float, wb: np.ndarray
) -> tuple[float, np.ndarray]:
    """A frame's setting: the pass's, with the auto loops' frame-to-frame hunting."""
    g = gain * float(np.exp(strength * rng.uniform(-0.02, 0.02)))
    return g, wb * (1.0 + strength * rng.uniform(-0.01, 0.01, 3))
