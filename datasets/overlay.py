"""Mask overlays and contact sheets: the pictures a person looks at to trust a label.

    overlay(color, mask, confidence=None) -> (H, W, 3) uint8 RGB
        each object value k of the mask tinted with palette_color(k), its outline drawn in
        full colour; with a confidence map, the tint fades where the mask decision was unsure
    contact_sheet(images, cols, captions) -> one uint8 RGB image of tiles in a grid

Used by the review report (datasets.review); the labeler and the demo may reuse them.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from datasets.errors import SessionError

# Saturated colours that rarely occur in a shelf bin or a tote; object k gets PALETTE[(k-1) % n].
PALETTE: tuple[tuple[int, int, int], ...] = (
    (0, 230, 64),  # green
    (255, 40, 200),  # magenta
    (0, 150, 255),  # blue
    (255, 200, 0),  # yellow
    (150, 70, 255),  # violet
    (255, 100, 0),  # orange
    (0, 220, 220),  # cyan
    (190, 255, 0),  # lime
)
REJECTED_RGB = (220, 30, 30)
OVERLAY_ALPHA = 0.55  # tint weight where the mask decision is fully confident
MIN_CONFIDENCE_ALPHA = 0.35  # fraction of OVERLAY_ALPHA kept where confidence is 0


def palette_color(value: int) -> tuple[int, int, int]:
    """RGB tint of mask value `value` (1 = first object of the round)."""
    if value < 1:
        raise ValueError(f"mask value 0 is background and has no tint, got {value}")
    return PALETTE[(value - 1) % len(PALETTE)]


def overlay(
    color: np.ndarray,
    mask: np.ndarray,
    confidence: np.ndarray | None = None,
    alpha: float = OVERLAY_ALPHA,
    outline: int = 1,
) -> np.ndarray:
    """Tint every object pixel of `mask` over `color`.

    color: (H, W, 3) uint8 RGB. mask: (H, W) uint8, 0 = background, k = k-th object.
    confidence: optional (H, W) uint8 0..255; the tint weight inside the mask is
    alpha * (MIN_CONFIDENCE_ALPHA + (1 - MIN_CONFIDENCE_ALPHA) * confidence / 255), so an
    unsure mask looks washed out. outline: thickness in pixels of the full-colour border
    drawn around each object (0 = none). Returns a new (H, W, 3) uint8 RGB image.
    """
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise SessionError(
            f"overlay: expected color uint8 (H, W, 3), got {color.dtype} {color.shape}"
        )
    if mask.shape != color.shape[:2]:
        raise SessionError(
            f"overlay: mask is {mask.shape[1]}x{mask.shape[0]} but color is "
            f"{color.shape[1]}x{color.shape[0]}"
        )
    if confidence is not None and confidence.shape != mask.shape:
        raise SessionError(
            f"overlay: confidence is {confidence.shape[1]}x{confidence.shape[0]} but mask is "
            f"{mask.shape[1]}x{mask.shape[0]}"
        )
    out = color.astype(np.float32)
    values = [int(v) for v in np.unique(mask) if v != 0]
    if not values:
        return color.copy()
    if confidence is None:
        weight = np.full(mask.shape, alpha, np.float32)
    else:
        c = confidence.astype(np.float32) / 255.0
        weight = alpha * (MIN_CONFIDENCE_ALPHA + (1.0 - MIN_CONFIDENCE_ALPHA) * c)
    for v in values:
        sel = mask == v
        tint = np.array(palette_color(v), np.float32)
        w = weight[sel][:, None]
        out[sel] = out[sel] * (1.0 - w) + tint * w
    result = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    if outline > 0:
        for v in values:
            sel = (mask == v).astype(np.uint8)
            contours, _ = cv2.findContours(sel, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(result, contours, -1, palette_color(v), outline, cv2.LINE_8)
    return result


def thumbnail(image: np.ndarray, width: int) -> np.ndarray:
    """Shrink (never enlarge) an (H, W, ...) image to `width` pixels, keeping its aspect."""
    h, w = image.shape[:2]
    if w <= width:
        return image.copy()
    height = max(1, round(h * width / w))
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def frame_border(image: np.ndarray, rgb: tuple[int, int, int], thickness: int = 4) -> np.ndarray:
    """A copy of an RGB image with a coloured border drawn inside its edges."""
    out = image.copy()
    t = max(1, min(thickness, out.shape[0] // 2, out.shape[1] // 2))
    out[:t], out[-t:], out[:, :t], out[:, -t:] = rgb, rgb, rgb, rgb
    return out


def contact_sheet(
    images: Sequence[np.ndarray],
    cols: int,
    captions: Sequence[str] | None = None,
    gap: int = 4,
    caption_height: int = 18,
    background: tuple[int, int, int] = (255, 255, 255),
) -> np.ndarray:
    """Tile RGB images row by row into one (H, W, 3) uint8 RGB image.

    images: uint8 (h, w, 3) RGB tiles (sizes may differ; each cell is as large as the
    largest tile). cols: tiles per row. captions: one short line per tile printed under it
    (cut to fit the cell), or None for no caption strip.
    """
    if not images:
        raise SessionError("contact_sheet: expected at least one image, got none")
    if cols < 1:
        raise SessionError(f"contact_sheet: expected cols >= 1, got {cols}")
    if captions is not None and len(captions) != len(images):
        raise SessionError(
            f"contact_sheet: expected one caption per image ({len(images)}), got {len(captions)}"
        )
    for i, im in enumerate(images):
        if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            raise SessionError(
                f"contact_sheet: image {i} is {im.dtype} {im.shape}, expected uint8 (h, w, 3)"
            )
    cell_h = max(im.shape[0] for im in images)
    cell_w = max(im.shape[1] for im in images)
    cap_h = caption_height if captions is not None else 0
    cols = min(cols, len(images))
    rows = -(-len(images) // cols)
    H = gap + rows * (cell_h + cap_h + gap)
    W = gap + cols * (cell_w + gap)
    sheet = np.empty((H, W, 3), np.uint8)
    sheet[:] = background
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        y = gap + r * (cell_h + cap_h + gap)
        x = gap + c * (cell_w + gap)
        sheet[y : y + im.shape[0], x : x + im.shape[1]] = im
        if captions is not None and captions[i]:
            _put_caption(sheet, captions[i], x, y + cell_h, cell_w, cap_h)
    return sheet


def _put_caption(sheet: np.ndarray, text: str, x: int, y: int, width: int, height: int) -> None:
    """Print one line into the strip sheet[y:y+height, x:x+width], cut to fit, never outside."""
    font, thick = cv2.FONT_HERSHEY_SIMPLEX, 1
    scale = min(0.4, max(0.25, (height - 4) / 30))
    text = text.encode("ascii", "replace").decode()
    while text and cv2.getTextSize(text, font, scale, thick)[0][0] > width - 2:
        text = text[:-2] + "~" if len(text) > 2 else ""
    strip = np.ascontiguousarray(sheet[y : y + height, x : x + width])
    (_, text_h), _ = cv2.getTextSize("Ag", font, scale, thick)
    baseline = min(height - 2, (height + text_h) // 2)
    cv2.putText(strip, text, (1, baseline), font, scale, (20, 20, 20), thick, cv2.LINE_AA)
    sheet[y : y + height, x : x + width] = strip
