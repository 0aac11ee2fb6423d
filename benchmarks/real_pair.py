"""`robolabel bench real-pair`: the real ARC 2017 SR300 pair (tests/data/arc2017-suction: an
empty red tote, then the same tote full of items, intrinsics only, the world outside the tote
changed) labeled as a user would label it (`import images`, then `label`, the default
config), in the framings and conditions another rig would give: cut to 16:9 or to narrower
columns, scaled to another resolution, turned by 90 or 180 degrees (a camera mounted on its
side or upside down), seen through a lens with barrel distortion (its coefficients in the
camera file), a brighter exposure, a noisier colour sensor, half the light, a box outside
the tote in the frame or in the background frame only, the background frame taken 2 px off,
a shadow over half of the frame, no depth along the image's lower edge, the frame's depth
scaled by 0.99 or 1.02 (a range scale that drifted between the passes), a grey tote.

Each framing is scored against coarse regions drawn by hand on the pair
(regions.json): the share of each item's core the mask covers (all must be found), and the
share of each empty region (the tote's walls, the neighbouring tote, the floor outside)
it covers (almost none may be); regions the framing cuts off are left out. Whether the
frame is accepted, and the reason when not, are the labeler's own. This is the one real
own-rig pair the project has: a measurement, not a tuning set (the config is the default).
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ARC = Path(__file__).resolve().parents[1] / "tests" / "data" / "arc2017-suction"
SIZE = (480, 640)  # the pair's rows, columns
DEPTH_SCALE = 0.0001  # m per unit of its depth PNGs
OBJECT, BACKGROUND = "test-image", "test-background"

Edit = Callable[[str, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def brighter(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The frame's exposure 20 % longer (an auto-exposure after dark items came in)."""
    if src == OBJECT:
        color = np.clip(color.astype(np.float32) * 1.2, 0, 255).astype(np.uint8)
    return color, depth


def _with_noise(src: str, color: np.ndarray, sd: float) -> np.ndarray:
    """`color` with Gaussian noise of `sd` grey levels, seeded per frame (each frame its own)."""
    rng = np.random.default_rng(1 if src == OBJECT else 2)
    noisy = color.astype(np.float32) + rng.normal(0.0, sd, color.shape).astype(np.float32)
    return np.clip(noisy + 0.5, 0, 255).astype(np.uint8)


def noisier(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A noisier colour sensor: noise of sd 4 grey levels on both frames (the SR300's own
    is about 1-2)."""
    return _with_noise(src, color, 4.0), depth


def dimmer(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A dimmer workcell: both frames at half the light, the sensor's noise (sd 2) on top."""
    return _with_noise(src, (color * np.float32(0.5)).astype(np.uint8), 2.0), depth


def thing_outside(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A blue box 8 cm tall on the floor left of the tote, in the frame only."""
    if src == OBJECT:
        color, depth = color.copy(), depth.copy()
        color[150:260, 10:80] = (220, 160, 40)
        box = depth[150:260, 10:80]
        box[box > 0] -= 800  # 0.1 mm units
    return color, depth


def thing_gone(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same box in the background frame only: it stood left of the tote during the
    background pass and is gone from the frame."""
    return thing_outside(OBJECT if src == BACKGROUND else BACKGROUND, color, depth)


def background_off(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The background frame taken 2 px right and 1 px down of the frame's viewpoint."""
    if src == BACKGROUND:
        M = np.float32([[1, 0, 2], [0, 1, 1]])
        h, w = depth.shape
        color = cv2.warpAffine(color, M, (w, h), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
        depth = cv2.warpAffine(depth, M, (w, h), flags=cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    return color, depth


def _shadow(color: np.ndarray, light: float, axis: int) -> np.ndarray:
    """`color` with a soft shadow over its second half along `axis` (1: the right half, 0:
    the lower half): the light falls to `light` of it over 15 % of the image from the middle
    on (a person or the arm between the lamp and the tote)."""
    n = color.shape[axis]
    ramp = np.clip((np.arange(n) / n - 0.5) / 0.15, 0.0, 1.0)
    gain = (1.0 - (1.0 - light) * ramp).astype(np.float32)
    gain = gain[None, :, None] if axis == 1 else gain[:, None, None]
    return np.clip(color * gain, 0, 255).astype(np.uint8)


def shadow_right(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The frame's right half in a shadow, at 0.4 of the light."""
    return (_shadow(color, 0.4, 1) if src == OBJECT else color), depth


def shadow_below(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The frame's lower half in a shadow, at 0.6 of the light."""
    return (_shadow(color, 0.6, 0) if src == OBJECT else color), depth


def no_depth_below(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """No depth in the lowest 30 rows of both frames (a depth camera whose field is narrower
    than the colour camera's it is registered to)."""
    depth = depth.copy()
    depth[-30:] = 0
    return color, depth


def _frame_depth_scaled(src: str, depth: np.ndarray, scale: float) -> np.ndarray:
    if src != OBJECT:
        return depth
    return np.clip(depth.astype(np.float32) * np.float32(scale) + 0.5, 0, 65535).astype(np.uint16)


def depth_nearer(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The frame's depth 1 % nearer than the background's (a depth sensor's range scale that
    drifted with its temperature between the passes: 6 mm at 0.6 m)."""
    return color, _frame_depth_scaled(src, depth, 0.99)


def depth_farther(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The frame's depth 2 % farther than the background's."""
    return color, _frame_depth_scaled(src, depth, 1.02)


def _units(z_m: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Depths in metres back to the pair's 0.1 mm units, 0 where `depth` had none."""
    return np.where(depth > 0, np.clip(np.rint(z_m * 1e4), 0, 65535), 0).astype(np.uint16)


def whole_mm(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both frames' depth in whole millimetres, as OpenNI2 gives it (PIXEL_FORMAT_DEPTH_1_MM);
    the SR300 pair is in 0.1 mm."""
    return color, _units(np.rint(depth.astype(np.float64) * 0.1) * 1e-3, depth)


# a structured-light sensor of the Kinect v1 class: focal length x baseline (580 px x 75 mm)
# and the sub-pixel step of its disparity (1/8 px): depth steps of 2.9 mm x z^2 (1 mm at 0.6 m)
DISPARITY_FB_PX_M = 43.5
DISPARITY_STEP_PX = 0.125


def disparity_steps(
    src: str, color: np.ndarray, depth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Both frames' depth read through a structured-light sensor's disparity, quantised in
    its sub-pixel steps."""
    z = np.maximum(depth.astype(np.float64) * 1e-4, 1e-3)
    d = np.rint(DISPARITY_FB_PX_M / z / DISPARITY_STEP_PX) * DISPARITY_STEP_PX
    return color, _units(DISPARITY_FB_PX_M / np.maximum(d, DISPARITY_STEP_PX), depth)


def grey_tote(src: str, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A grey tote: the saturated reds of both frames (the tote, and the red of the items)
    blended into their grey, smoothly by hue and saturation so that both frames change
    alike."""
    hsv = cv2.cvtColor(color, cv2.COLOR_BGR2HSV).astype(np.float32)
    hue, sat = hsv[..., 0], hsv[..., 1]
    red = np.clip((sat - 60) / 60, 0, 1) * np.clip(1 - np.minimum(hue, 180 - hue) / 15, 0, 1)
    grey = cv2.cvtColor(color, cv2.COLOR_BGR2GRAY).astype(np.float32)[..., None]
    out = color * (1 - red[..., None]) + grey * red[..., None]
    return np.clip(out, 0, 255).astype(np.uint8), depth


def grey_tote_no_depth_below(
    src: str, color: np.ndarray, depth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """A grey tote, no depth in the lowest 30 rows (grey_tote, no_depth_below)."""
    return no_depth_below(src, *grey_tote(src, color, depth))


@dataclass(frozen=True)
class Framing:
    """The pair resampled by `scale` (colour bilinearly, depth by the nearest pixel), its
    `edit(src, BGR colour, depth units)` applied, then `rows` and `cols` (of the scaled
    image; None: all) kept and the result turned `turns` quarter turns clockwise (a camera
    mounted on its side: 1; upside down: 2); with `dist` (OpenCV's k1 k2 p1 p2 k3) the
    framed pair as a lens with that distortion shows it, its camera file saying so."""

    name: str
    scale: float = 1.0
    rows: tuple[int, int] | None = None
    cols: tuple[int, int] | None = None
    turns: int = 0
    edit: Edit | None = None
    dist: tuple[float, float, float, float, float] | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """The scaled image's (rows, columns), before the cut."""
        return round(SIZE[0] * self.scale), round(SIZE[1] * self.scale)

    @property
    def cut(self) -> tuple[tuple[int, int], tuple[int, int]]:
        """The rows and the columns of the scaled image the framing keeps."""
        return self.rows or (0, self.shape[0]), self.cols or (0, self.shape[1])

    @property
    def framed_shape(self) -> tuple[int, int]:
        """The framed pair's (rows, columns): cut, then turned."""
        (r0, r1), (c0, c1) = self.cut
        return (r1 - r0, c1 - c0) if self.turns % 2 == 0 else (c1 - c0, r1 - r0)

    def frame(self, img: np.ndarray, linear: bool = False) -> np.ndarray:
        """An image of the scaled pair (or a region mask) cut, turned and distorted as the
        framing (resampled bilinearly when `linear`, else by the nearest pixel)."""
        (r0, r1), (c0, c1) = self.cut
        img = np.ascontiguousarray(np.rot90(img[r0:r1, c0:c1], -self.turns))
        if self.dist is None:
            return img
        flags = cv2.INTER_LINEAR if linear else cv2.INTER_NEAREST
        map_x, map_y = self._lens_maps
        out = cv2.remap(img.astype(np.uint8) if img.dtype == bool else img, map_x, map_y,
                        flags, borderMode=cv2.BORDER_CONSTANT)  # fmt: skip
        return out > 0 if img.dtype == bool else out

    @cached_property
    def _lens_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) float32 maps of the lens: each pixel of the distorted image shows the
        undistorted ray through it (made once: frame() resamples every image and region)."""
        h, w = self.framed_shape
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        K = self.K()
        pts = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), K, np.array(self.dist))
        src = (pts.reshape(h, w, 2) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]).astype(np.float32)
        return src[..., 0], src[..., 1]

    def K(self) -> np.ndarray:
        """The framed pair's 3x3 camera matrix (scaled, cut and turned with the pixels)."""
        K = np.loadtxt(ARC / "test-camera-intrinsics.txt")
        K[:2, :2] *= self.scale
        K[:2, 2] = (K[:2, 2] + 0.5) * self.scale - 0.5  # pixel centres
        (r0, r1), (c0, c1) = self.cut
        K[0, 2] -= c0
        K[1, 2] -= r0
        w, h = c1 - c0, r1 - r0
        for _ in range(self.turns % 4):  # a clockwise quarter turn: (x, y) -> (h - 1 - y, x)
            K[0, 0], K[1, 1], K[0, 2], K[1, 2] = K[1, 1], K[0, 0], h - 1 - K[1, 2], K[0, 2]
            w, h = h, w
        return K

    def camera_file(self, folder: Path) -> Path:
        """The camera file write_rig wrote: K.txt (a 3x3 K), or camera.json with the lens
        distortion."""
        return folder / ("K.txt" if self.dist is None else "camera.json")

    def write_rig(self, folder: Path) -> Path:
        """The framing as the folder a user brings to `import images` (tote.color.png /
        tote.depth.png, background/tote.*), and its camera file beside it (camera_file): the
        path of the rig folder."""
        rig = folder / "rig"
        (rig / "background").mkdir(parents=True)
        for src, dst in ((OBJECT, rig / "tote"), (BACKGROUND, rig / "background" / "tote")):
            color = cv2.imread(str(ARC / f"{src}.color.png"))
            depth = cv2.imread(str(ARC / f"{src}.depth.png"), cv2.IMREAD_UNCHANGED)
            if self.scale != 1:
                size = self.shape[::-1]
                color = cv2.resize(color, size, interpolation=cv2.INTER_LINEAR)
                depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
            if self.edit is not None:
                color, depth = self.edit(src, color, depth)
            cv2.imwrite(f"{dst}.color.png", self.frame(color, linear=True))
            cv2.imwrite(f"{dst}.depth.png", self.frame(depth))
        K = self.K()
        np.savetxt(folder / "K.txt", K)
        if self.dist is not None:
            h, w = self.framed_shape
            camera = {"width": w, "height": h, "K": K.tolist(), "dist": list(self.dist)}
            (folder / "camera.json").write_text(json.dumps(camera))
        return rig

    def regions(self) -> dict[str, dict[str, np.ndarray]]:
        """The hand-drawn regions (group "items" or "empty" -> name -> (H, W) bool), in the
        framing; those it cuts off left out."""
        drawn = json.loads((ARC / "regions.json").read_text())
        out: dict[str, dict[str, np.ndarray]] = {}
        for group in ("items", "empty"):
            out[group] = {}
            for name, r in drawn[group].items():
                m = self.frame(region_mask(r, self.shape, self.scale))
                if m.any():
                    out[group][name] = m
        return out

    def covered(self, mask: np.ndarray) -> dict[str, dict[str, float]]:
        """The share of each region (group -> name) that `mask` ((H, W) bool, in the
        framing) covers."""
        return {
            g: {k: float(mask[m].mean()) for k, m in rs.items()} for g, rs in self.regions().items()
        }


def region_mask(r: list, shape: tuple[int, int], scale: float = 1.0) -> np.ndarray:
    """(H, W) bool of a drawn region: a box [x0, y0, x1, y1] or a polygon [[x, y], ...], in
    the pair's pixels, scaled."""
    z = np.zeros(shape, np.uint8)
    if isinstance(r[0], list):
        cv2.fillPoly(z, [np.round(np.array(r, np.float64) * scale).astype(np.int32)], 1)
    else:
        x0, y0, x1, y1 = (int(round(v * scale)) for v in r)
        z[y0:y1, x0:x1] = 1
    return z > 0


FRAMINGS = [
    Framing("whole pair"),
    Framing("rows 60-420 (16:9)", rows=(60, 420)),
    Framing("rows 90-450 (16:9)", rows=(90, 450)),
    Framing("rows 120-480 (16:9)", rows=(120, 480)),
    Framing("rows 3-480", rows=(3, 480)),
    Framing("columns 0-540", cols=(0, 540)),
    Framing("columns 80-560", cols=(80, 560)),
    Framing("columns 100-640", cols=(100, 640)),
    Framing("rows 40-440, columns 40-600", rows=(40, 440), cols=(40, 600)),
    Framing("0.5x", scale=0.5),
    Framing("1.5x", scale=1.5),
    Framing("2x", scale=2.0),
    Framing("turned 90 deg", turns=1),
    Framing("turned 180 deg", turns=2),
    Framing("lens distortion", dist=(-0.25, 0.1, 0.0, 0.0, 0.0)),
    Framing("frame 20 % brighter", edit=brighter),
    Framing("colour noise sd 4", edit=noisier),
    Framing("half the light", edit=dimmer),
    Framing("a box outside the tote", edit=thing_outside),
    Framing("a box outside the tote gone", edit=thing_gone),
    Framing("background 2 px off", edit=background_off),
    Framing("a shadow over the right half", edit=shadow_right),
    Framing("a shadow over the lower half", edit=shadow_below),
    Framing("no depth in the lowest 30 rows", edit=no_depth_below),
    Framing("the frame's depth 1 % nearer", edit=depth_nearer),
    Framing("the frame's depth 2 % farther", edit=depth_farther),
    Framing("a grey tote", edit=grey_tote),
    Framing("a grey tote, no depth in the lowest 30 rows", edit=grey_tote_no_depth_below),
    Framing("depth in whole millimetres", edit=whole_mm),
    Framing("depth in disparity steps", edit=disparity_steps),
]


@dataclass
class FramingScore:
    name: str
    accepted: bool
    reason: str | None
    items: dict[str, float]  # each item core's share covered
    empty: dict[str, float]  # each empty region's share covered
    stats: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        items = list(self.items.values())
        worst = max(self.empty, key=self.empty.get) if self.empty else None
        if worst is not None and self.empty[worst] == 0.0:
            worst = None  # nothing of the empty regions labeled
        return {
            "accepted": self.accepted,
            "reason": self.reason,
            "items_mean": float(np.mean(items)),
            "items_min": float(np.min(items)),
            "empty_max": self.empty[worst] if worst else 0.0,
            "empty_worst": worst,
            "items": self.items,
            "empty": self.empty,
            **self.stats,
        }


def label_framing(framing: Framing, folder: Path) -> FramingScore:
    """Import and label one framing as a user would (the default config); its scores."""
    from datasets.importers.images import import_images
    from datasets.labels import open_run
    from datasets.session import Session
    from labeler.run import label_session

    rig = framing.write_rig(folder)
    camera = framing.camera_file(folder)
    out = import_images(rig, folder / "session", camera=camera, depth_scale=DEPTH_SCALE)
    label_session(out, run="bench", overlays=False)
    session = Session.open(out)
    lf = next(open_run(session, "bench").frames())
    K = session.intrinsics
    mask = lf.mask() > 0 if lf.has_mask else np.zeros((K.height, K.width), bool)
    share = framing.covered(mask)
    stats = lf.label.get("stats", {})
    return FramingScore(
        framing.name, bool(lf.accepted), lf.label.get("reason"), share["items"], share["empty"],
        {"quality": lf.label.get("quality"), "coarse_step": stats.get("coarse_step")},
    )  # fmt: skip


@dataclass
class RealPairResult:
    scores: list[FramingScore]

    def to_dict(self) -> dict[str, Any]:
        framings = {s.name: s.to_dict() for s in self.scores}
        return {
            "pair": "arc2017-suction",
            "framings": framings,
            "accepted": sum(s.accepted for s in self.scores),
            "items_mean": float(np.mean([f["items_mean"] for f in framings.values()])),
        }


def bench_real_pair(
    framings: list[Framing] | None = None,
    progress: Callable[[str], None] | None = None,
    workdir: Path | None = None,
) -> RealPairResult:
    scores = []
    with tempfile.TemporaryDirectory(prefix="robolabel-real-pair-", dir=workdir) as tmp:
        for i, framing in enumerate(framings or FRAMINGS):
            if progress:
                progress(f"{framing.name}: import and label")
            scores.append(label_framing(framing, Path(tmp) / f"f{i}"))
    return RealPairResult(scores)
