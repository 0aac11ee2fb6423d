"""A pre-scanned model of the empty workcell (the APC bin and tote models: colored point
clouds in workcell coordinates): its interior, the faces the scan lacks, and the background
frame each view would have seen, rendered from it.

    faces = model_faces(points, camera_centers)      # interior box, each face's state
    solid = complete_faces(points, faces, spacing)   # the scan plus its missing solid faces
    bg = render_background(points, colors, T_workcell_camera, K)   # RenderedBackground

A face of the interior box is "scanned" (the model has points over it), "open" (the cameras
look in through it: a shelf bin's front, a tote's top) or "missing" (solid but not scanned:
the APC bin models have no floor and no back wall). Missing faces are filled with a plane of
points, so the floor an object stands on is background to the 3D pipeline; their colour is
unknown, so the 2D pipeline says nothing there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from robot_io.types import Intrinsics, RGBDFrame

FACES = ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")
# a face is scanned when points within FACE_BAND_M of its plane cover this share of its
# FACE_CELL_M cells: a wall scanned from a few views covers most of it, a floor seen only
# along its edges (where it meets the walls) a small share
FACE_BAND_M = 0.015
FACE_CELL_M = 0.02
FACE_COVERED = 0.3
# the interior spans the model's points between these percentiles per axis (stray points of
# the scan beyond the walls do not grow it)
EXTENT_PERCENTILES = (1.0, 99.0)


@dataclass
class ModelFaces:
    """interior: (2, 3) box in workcell coordinates. faces: face name -> "scanned", "open" or
    "missing"; coverage: face name -> the share of its cells the scan covers."""

    interior: np.ndarray
    faces: dict[str, str]
    coverage: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "interior": np.round(self.interior, 4).tolist(),
            "faces": dict(self.faces),
            "coverage": {k: round(v, 3) for k, v in self.coverage.items()},
        }


def _face_geometry(box: np.ndarray, face: str) -> tuple[int, float, tuple[int, int]]:
    axis = "xyz".index(face[0])
    pos = float(box[0, axis] if face.endswith("min") else box[1, axis])
    others = tuple(a for a in range(3) if a != axis)
    return axis, pos, others  # type: ignore[return-value]


def model_faces(points: np.ndarray, camera_centers: np.ndarray) -> ModelFaces:
    """The interior box of a model ((N, 3) points, workcell frame) and the state of each of
    its faces, given where the cameras are ((M, 3), workcell frame)."""
    lo, hi = np.percentile(points, EXTENT_PERCENTILES, axis=0)
    box = np.array([lo, hi])
    faces: dict[str, str] = {}
    coverage: dict[str, float] = {}
    for face in FACES:
        axis, pos, (a, b) = _face_geometry(box, face)
        inward = 1.0 if face.endswith("min") else -1.0
        off = (points[:, axis] - pos) * inward  # >= 0 on the interior side
        band = points[(off > -FACE_BAND_M) & (off < FACE_BAND_M)]
        na = max(int(np.ceil((hi[a] - lo[a]) / FACE_CELL_M)), 1)
        nb = max(int(np.ceil((hi[b] - lo[b]) / FACE_CELL_M)), 1)
        ia = np.clip(((band[:, a] - lo[a]) / FACE_CELL_M).astype(int), 0, na - 1)
        ib = np.clip(((band[:, b] - lo[b]) / FACE_CELL_M).astype(int), 0, nb - 1)
        cells = np.zeros((na, nb), bool)
        cells[ia, ib] = True
        coverage[face] = float(cells.mean())
        outside = (camera_centers[:, axis] - pos) * inward < 0  # cameras beyond this face
        if len(camera_centers) and outside.mean() > 0.5:
            faces[face] = "open"
        elif coverage[face] >= FACE_COVERED:
            faces[face] = "scanned"
        else:
            faces[face] = "missing"
    return ModelFaces(box, faces, coverage)


# a missing face that the cameras look at (its normal within ~45 deg of their optical axes)
# is placed where the frames see a plane: the densest PLANE_BIN_M slab of the frames' points
# from PLANE_SEARCH_M inside the model's own extent to 1 cm beyond it, if it holds
# PLANE_SHARE of them (a back wall is the one big plane there; objects are not). A face seen
# at a grazing angle (a floor, from the front) keeps the model's extent: its depth is the
# least reliable there (and a shiny floor's readings fall below it).
PLANE_SEARCH_M = 0.04
PLANE_BIN_M = 0.002
PLANE_SHARE = 0.05
FACING_COS = 0.7


def place_missing_faces(
    faces: ModelFaces, frame_points: np.ndarray, optical_axes: np.ndarray
) -> ModelFaces:
    """The missing faces the cameras look at ((M, 3) optical axes, workcell frame) moved to
    where the frames ((N, 3) points, workcell frame) see them: a scan's side walls often run
    on past its back wall, so the model's extent alone puts that face a few cm off."""
    box = faces.interior.copy()
    placed = dict(faces.coverage)
    for face, state in faces.faces.items():
        if state != "missing" or len(frame_points) == 0 or len(optical_axes) == 0:
            continue
        axis, pos, (a, b) = _face_geometry(faces.interior, face)
        if np.median(np.abs(optical_axes[:, axis])) < FACING_COS:
            continue
        inward = 1.0 if face.endswith("min") else -1.0
        lateral = np.ones(len(frame_points), bool)
        for o in (a, b):
            lateral &= (frame_points[:, o] > box[0, o] + 0.02) & (
                frame_points[:, o] < box[1, o] - 0.02
            )
        c = frame_points[lateral, axis]
        off = (c - pos) * inward  # > 0 inside the model's extent
        c = c[(off > -0.01) & (off < PLANE_SEARCH_M)]
        if len(c) < 200:
            continue
        edges = np.arange(pos - PLANE_SEARCH_M, pos + PLANE_SEARCH_M + PLANE_BIN_M, PLANE_BIN_M)
        hist, _ = np.histogram(c, edges)
        k = int(np.argmax(hist))
        if hist[k] < PLANE_SHARE * len(c):
            continue
        near = c[np.abs(c - (edges[k] + PLANE_BIN_M / 2)) < 2 * PLANE_BIN_M]
        box[0 if face.endswith("min") else 1, axis] = float(np.median(near))
        placed[face + "_from_frames"] = float(np.median(near))
    return ModelFaces(box, dict(faces.faces), placed)


def face_colors(
    faces: ModelFaces, frame_points: np.ndarray, frame_colors: np.ndarray
) -> dict[str, np.ndarray]:
    """The colour (3,) uint8 of each missing face as the frames show it: the median colour
    of the frames' points within FACE_BAND_M of the face, inside its rectangle (objects on
    it are a minority of what all the views see of a floor or a back wall). Faces the
    frames show too little of (< 500 points) are left out (their colour stays unknown)."""
    out: dict[str, np.ndarray] = {}
    box = faces.interior
    for face, state in faces.faces.items():
        if state != "missing":
            continue
        axis, pos, (a, b) = _face_geometry(box, face)
        on = np.abs(frame_points[:, axis] - pos) < FACE_BAND_M
        for o in (a, b):
            on &= (frame_points[:, o] > box[0, o]) & (frame_points[:, o] < box[1, o])
        if int(on.sum()) >= 500:
            out[face] = np.median(frame_colors[on], axis=0).astype(np.uint8)
    return out


def complete_faces(
    points: np.ndarray,
    faces: ModelFaces,
    spacing: float,
    colors: dict[str, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, 3) points of the model's missing faces (planes over the interior box's faces,
    every `spacing` m), their (K, 3) uint8 colours and (K,) bool "colour known" (a face
    whose colour `colors` gives)."""
    box = faces.interior
    out, rgb, known = [], [], []
    for face, state in faces.faces.items():
        if state != "missing":
            continue
        axis, pos, (a, b) = _face_geometry(box, face)
        ga = np.arange(box[0, a], box[1, a] + spacing / 2, spacing)
        gb = np.arange(box[0, b], box[1, b] + spacing / 2, spacing)
        A, B = np.meshgrid(ga, gb, indexing="ij")
        p = np.zeros((A.size, 3))
        p[:, axis] = pos
        p[:, a] = A.ravel()
        p[:, b] = B.ravel()
        out.append(p)
        c = None if colors is None else colors.get(face)
        rgb.append(np.tile(np.zeros(3, np.uint8) if c is None else c, (len(p), 1)))
        known.append(np.full(len(p), c is not None))
    if not out:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, bool)
    return np.concatenate(out), np.concatenate(rgb), np.concatenate(known)


@dataclass
class RenderedBackground(RGBDFrame):
    """A background frame rendered from a model. unseen: (H, W) bool pixels whose colour
    the model does not know (its filled-in faces, or nothing at all): the 2D pipeline says
    nothing there."""

    unseen: np.ndarray | None = None


def render_background(
    points: np.ndarray,
    colors: np.ndarray | None,
    T_workcell_camera: np.ndarray,
    K: Intrinsics,
    known: np.ndarray | None = None,
    T_world_camera: np.ndarray | None = None,
) -> RenderedBackground:
    """The view of a colored point cloud ((N, 3) workcell frame, (N, 3) uint8 RGB or None)
    from a camera at T_workcell_camera: each point splatted into a z-buffer at the
    resolution where the points are about a pixel apart, small gaps filled, then brought to
    full resolution. known: (N,) bool points whose colour is real (default: all of them when
    colors are given). T_world_camera: the pose the rendered frame carries. A gap between
    splatted cells takes the weighted mean of the cells around it (_fill_gaps, ~1.5 ms for a
    640x480 view; OpenCV's Telea inpainting took ~75 ms, and its float32 depth there ranged
    from -2.3 to 3.3 m between points 0.3 to 0.8 m away)."""
    H, W = K.height, K.width
    T = np.linalg.inv(T_workcell_camera)
    p = points @ T[:3, :3].T + T[:3, 3]
    # the points' attributes are gathered once, for the z-buffer's winners only: indices
    # compose (front, then inside, then nearest) where gathering every array at each step
    # took ~12 ms of a 640x480 view
    front = np.flatnonzero(p[:, 2] > 0.05)
    uv = K.project(p if len(front) == len(p) else p[front])
    inside = (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
    kept = front[inside]
    s = _render_step(len(kept), H, W)
    h, w = -(-H // s), -(-W // s)
    iu = np.clip(np.rint(uv[:, 0] / s).astype(int), 0, w - 1)
    iv = np.clip(np.rint(uv[:, 1] / s).astype(int), 0, h - 1)
    pix = (iv * w + iu)[inside]
    z = p[kept, 2]
    near = nearest_per_pixel(pix, z, h * w)
    won, at = kept[near], pix[near]
    depth = np.zeros(h * w, np.float32)
    color = np.zeros((h * w, 3), np.uint8)
    seen = np.zeros(h * w, np.uint8)
    depth[at] = z[near]
    if colors is not None:
        for ch in range(3):  # a channel at a time: row gathers of 3 bytes are slower
            color[at, ch] = colors[won, ch]
        seen[at] = 1 if known is None else known[won]
    depth, color, seen = depth.reshape(h, w), color.reshape(h, w, 3), seen.reshape(h, w)
    hole = (depth == 0).astype(np.uint8)
    depth = _fill_gaps(depth, hole) * (_small(hole, 2) | (hole == 0))
    color = _fill_gaps(color, hole | (1 - seen))
    seen = (seen > 0) | (_small(hole, 2) & (cv2.dilate(seen, np.ones((3, 3), np.uint8)) > 0))
    depth_f = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST).astype(np.float32)
    color_f = cv2.resize(color, (W, H), interpolation=cv2.INTER_LINEAR)
    seen_f = cv2.resize(seen.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
    return RenderedBackground(color_f, depth_f, K, T_world_camera, unseen=~seen_f | (depth_f == 0))


def nearest_per_pixel(pix: np.ndarray, z: np.ndarray, n_pixels: int) -> np.ndarray:
    """The z-buffer's winners: for each pixel some point lands on, the index of its nearest
    point (of equally near ones the first). Two scatter-minimum passes (np.minimum.at), ~1 ms
    for 100,000 points, where a stable argsort and np.unique took ~20 ms."""
    zmin = np.full(n_pixels, np.inf, z.dtype)
    np.minimum.at(zmin, pix, z)
    cand = np.flatnonzero(z == zmin[pix])
    first = np.full(n_pixels, len(z), np.int64)
    np.minimum.at(first, pix[cand], cand)
    return first[first < len(z)]


def _render_step(n: int, H: int, W: int) -> int:
    """The subsampling at which n points spread over the image are about a pixel apart (at
    most 8): a sparse scan is splatted at coarse resolution, not left full of gaps."""
    s = 1
    while s < 8 and n < 0.5 * (H // s) * (W // s):
        s *= 2
    return s


_GAP_KERNEL = np.array([1, 4, 6, 4, 1], np.float32)  # binomial 5-tap: nearer cells weigh more


def _fill_gaps(img: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """img with each hole pixel the weighted mean of the non-hole pixels within 2 px
    (normalised convolution); hole pixels with none stay as they are."""
    known = (hole == 0).astype(np.float32)
    f = img.astype(np.float32) * (known if img.ndim == 2 else known[..., None])
    num = cv2.sepFilter2D(f, -1, _GAP_KERNEL, _GAP_KERNEL, borderType=cv2.BORDER_CONSTANT)
    den = cv2.sepFilter2D(known, -1, _GAP_KERNEL, _GAP_KERNEL, borderType=cv2.BORDER_CONSTANT)
    fill = (hole > 0) & (den > 0)
    # the whole image divided, then copied where it fills (the quotients of den 0 are nan
    # and stay out): gathering and scattering the hole pixels cost ~2 ms more
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = num / (den if img.ndim == 2 else den[..., None])
        if img.dtype == np.uint8:
            mean = np.rint(mean, out=mean)
        mean = mean.astype(img.dtype, copy=False)
    return cv2.copyTo(mean, fill.view(np.uint8), img.copy())


def _small(hole: np.ndarray, r: int) -> np.ndarray:
    """(h, w) bool: hole pixels within r of a non-hole pixel."""
    return (cv2.distanceTransform(hole, cv2.DIST_L2, 3) <= r) & (hole > 0)
