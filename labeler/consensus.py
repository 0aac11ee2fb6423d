"""Round consensus: the per-view masks of one round, fused in 3D and projected back.

    views = [ConsensusView(mask, depth, background_depth, T_world_camera, weight), ...]
    result = round_consensus(views, K, T_world_box, box, config.consensus)
    result.masks[i]   (H, W) bool, view i corrected     result.agreement[i]   IoU before/after

Every view of a round sees the same object in the same place from a known pose, so where one
view lacks evidence (a thin object seen edge-on, a transparent or black object without depth
return, a hole in the mask) the others supply it. The steps:

1. region: the box around the views' object points (mask pixels with depth, 2nd to 98th
   percentile, grown by `region_margin_m`); for an object mostly without depth, a coarse
   visual hull (`coarse_voxel_m`, masks dilated) over the interior box: its box, and its
   cells.
2. carve (an object mostly without depth): every voxel (`voxel_m`, on one lattice over the
   interior) of the region that lies in or beside a cell of the coarse hull is projected
   into every view and collects weighted votes (the view's weight: its quality).
   A view votes *free* where its mask says background and the voxel lies on or in front of
   the measured surface, or where no depth returned, and where its mask says object but the
   voxel lies in front of a depth that moved toward the camera (free space before the
   object's own surface); *object* where its mask says object and the voxel is on the
   measured surface or there is no depth (weakly where the depth did not move: seen
   through, or flush); no vote where its own surface hides the voxel. A voxel is occupied
   with `min_support` object votes and free votes at most `free_share` of its votes.
3. project back, per view, on every `vote_step`-th pixel of the view's crop first and then
   on every pixel near a sample whose decision changed: a pixel with depth (that moved
   toward the camera where the view says object; in a round with a voxel hull, one within
   `hull_vote_px` of the view's mask or the hull's image) has its surface point projected
   into the `neighbours` nearest views, which vote with their masks where they see the
   point (not where their own surface hides it); a pixel without depth has points along its
   ray tested the same way (an object the sensor sees: edges, a thin object edge-on) or
   takes the carved voxels' image (an object without depth return). The view's own mask
   counts as one vote and stays unless a `decisive` share of the votes is against it.
4. correct: where the consensus and the view's mask disagree over a region (not the one- or
   two-pixel band along the edges), the consensus wins; a view its own quality accepted
   gives way only to wider, larger disagreements, a rejected view that holds little of the
   object (`bare_share`) takes what the consensus adds whole (a sliver seen edge-on is
   thinner than the edge band), and a view whose projection the voxel hull made mostly
   (`max_hull_share`) is left as it is, but for its gaps: in a round with a hull, what a
   closing `gap_close_m` wide adds to a view's mask is taken where the hull projects too.

Arrays: masks (H, W) bool, depth (H, W) float32 m (0 = no return), poses (4, 4) T_world_camera,
the box (2, 3) min/max corners in the box frame (T_world_box: the workcell's pose).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from labeler.config import ConsensusConfig
from labeler.fuse import fill_holes
from labeler.roi import box_corners
from robot_io.poses import invert
from robot_io.types import Intrinsics


@dataclass
class ConsensusView:
    """One view of the round. mask (H, W) bool: its per-view label; depth (H, W) float32 m;
    background_depth (H, W) float32 m or None: its background frame's depth (tells a surface
    that moved toward the camera from one the sensor sees through); weight: 0..1, how much
    the view's votes count; accepted: whether its own quality accepted it (such a view keeps
    its mask but for large disagreements)."""

    mask: np.ndarray
    depth: np.ndarray
    background_depth: np.ndarray | None
    T_world_camera: np.ndarray
    weight: float = 1.0
    accepted: bool = True
    T_camera_world: np.ndarray = field(init=False, repr=False)  # the inverse, kept

    def __post_init__(self) -> None:
        self.T_camera_world = invert(np.asarray(self.T_world_camera, np.float64))


@dataclass
class ConsensusResult:
    """masks[i]: (H, W) bool, view i after the correction; projected[i]: (H, W) bool, the
    consensus object as view i sees it; stats[i]: pixels before/after, added, removed and
    agreement (IoU of the per-view mask with the consensus projection; 1 where the round did
    not judge the view, stats[i]["judged"] False); round_stats: voxels,
    timing, views."""

    masks: list[np.ndarray]
    projected: list[np.ndarray]
    stats: list[dict[str, Any]]
    round_stats: dict[str, Any] = field(default_factory=dict)

    @property
    def agreement(self) -> list[float]:
        return [s["agreement"] for s in self.stats]


@lru_cache(maxsize=4)
def _rays(K: Intrinsics) -> np.ndarray:
    """(H, W, 3) float32 camera-frame ray of every pixel (z = 1), kept per camera."""
    return K.rays().astype(np.float32)


def _grid(lo: np.ndarray, hi: np.ndarray, voxel: float) -> tuple[np.ndarray, tuple[int, ...]]:
    """(N, 3) voxel centers (box frame) of the box [lo, hi] and the grid's shape (nx, ny, nz)."""
    n = np.maximum(np.ceil((hi - lo) / voxel).astype(int), 1)
    axes = [lo[k] + (np.arange(n[k]) + 0.5) * voxel for k in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return g.astype(np.float32), tuple(int(v) for v in n)


def _project(
    points: np.ndarray, T_camera_box: np.ndarray, K: Intrinsics, with_uv: bool = False
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Pixel index (N,) int (row-major, -1 outside the image or behind), column/row (N, 2)
    int (with_uv, else None) and camera depth z (N,) of (N, 3) box-frame points in one
    camera. Undistorted: one 3x4 transform (OpenCV) by the pixel projection matrix."""
    pts = np.ascontiguousarray(points, np.float32).reshape(-1, 1, 3)
    if K.distorted:
        pc = cv2.transform(pts, T_camera_box[:3].astype(np.float32)).reshape(-1, 3)
        z = pc[:, 2]
        front = z > 0.02
        uv = np.full((len(pc), 2), -1, np.int32)
        if front.any():
            uv[front] = np.floor(K.project(pc[front]) + 0.5).astype(np.int32)
        u, v = uv[:, 0], uv[:, 1]
        uv = uv if with_uv else None
    else:
        P = np.array([[K.fx, 0.0, K.cx + 0.5], [0.0, K.fy, K.cy + 0.5], [0.0, 0.0, 1.0]])
        q = cv2.transform(pts, (P @ T_camera_box[:3]).astype(np.float32)).reshape(-1, 3)
        z = q[:, 2]
        front = z > 0.02
        zf = np.where(front, z, np.float32(1.0))
        u = np.floor(q[:, 0] / zf).astype(np.int32)
        v = np.floor(q[:, 1] / zf).astype(np.int32)
        uv = np.stack([u, v], axis=1) if with_uv else None
    # 0 <= u < width in one comparison: a negative column read as unsigned is beyond it
    inside = front & (u.view(np.uint32) < K.width) & (v.view(np.uint32) < K.height)
    idx = np.where(inside, v * K.width + u, -1)
    return idx, uv, z


def _tolerance(z: np.ndarray, voxel: float, cfg: ConsensusConfig) -> np.ndarray:
    """How far (m) from a measured surface a voxel center still counts as on it: the voxel's
    half diagonal plus the larger of the configured floor and noise_k depth-noise sigmas."""
    sigma = cfg.depth_noise_a + cfg.depth_noise_b * z * z
    return 0.87 * voxel + np.maximum(cfg.depth_tol_m, cfg.noise_k * sigma)


def _seen(idx: np.ndarray) -> np.ndarray | slice | None:
    """Which of the projected points a view sees (idx >= 0): None for none, a whole slice
    for all (the usual case near the object: no gather and scatter), else (N,) bool."""
    seen = idx >= 0
    n = np.count_nonzero(seen)
    return None if n == 0 else slice(None) if n == len(idx) else seen


def _votes(
    points: np.ndarray,
    views: list[ConsensusView],
    masks: list[np.ndarray],
    K: Intrinsics,
    T_box_world: np.ndarray,
    voxel: float,
    cfg: ConsensusConfig,
    share: float | None = None,
    drop: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """(object votes, free votes), each (N,) float32 weighted, of (N, 3) box-frame voxel
    centers (see the module docstring, step 2). share: the free share the caller's
    occupancy test allows (default cfg.free_share). A voxel that cannot be occupied any
    more, even if every view still to come voted object, is dropped from the views after
    (most of a region is air that the first views call free; dropped once a fifth of the
    voxels can be): its object votes are returned as -1. The votes of the other voxels are
    the sums over all views, added in the same order as without the drop. On the hull
    round of `bench speed`: 16.0 -> 11.9 ms for the coarse grid's 32,400 voxels. drop
    False: every voxel through every view (the check of the drop)."""
    share = cfg.free_share if share is None else share
    pos = np.zeros(len(points), np.float32)
    free = np.zeros(len(points), np.float32)
    T_world_box = invert(T_box_world)
    # the most object votes the views after view k can still add
    most = max(1.0, cfg.see_through_weight)
    ahead = np.cumsum([most * v.weight for v in views][::-1])[::-1].tolist()[1:] + [0.0]
    alive: np.ndarray | None = None  # indices of the voxels still undecided (None: all)
    pts = points
    for k, (v, m) in enumerate(zip(views, masks, strict=True)):
        idx, _, z = _project(pts, v.T_camera_world @ T_world_box, K)
        seen = _seen(idx)
        if seen is not None:
            j = idx[seen]
            zs = z[seen]
            mk = np.take(m, j)
            d = np.take(v.depth, j)
            tol = _tolerance(zs, voxel, cfg)
            has = d > 0
            before = has & (zs < d - tol)  # in front of the measured surface
            on = has & ~before & (zs < d + tol)  # on it (behind it: hidden, no vote)
            if v.background_depth is not None:
                b = np.take(v.background_depth, j)
                moved = has & ((b <= 0) | (d < b - (tol - 0.87 * voxel)))
            else:
                moved = has
            f = (~mk & (~has | before | on)) | (mk & moved & before)
            p = (mk & (on | ~has)).astype(np.float32)
            p += cfg.see_through_weight * (mk & ~moved & before)
            at = seen if alive is None else alive[seen]
            free[at] += v.weight * f
            pos[at] += v.weight * p
        if drop and k + 1 < len(views):
            pa, fa = (pos, free) if alive is None else (pos[alive], free[alive])
            reach = pa + np.float32(ahead[k])
            dead = (reach < cfg.min_support - 1e-3) | (fa * (1.0 - share) > share * reach + 1e-3)
            if np.count_nonzero(dead) > 0.2 * len(dead):
                alive = np.flatnonzero(~dead) if alive is None else alive[~dead]
                pts = points[alive]
    if alive is not None:
        dropped = np.ones(len(points), bool)
        dropped[alive] = False
        pos[dropped] = -1.0
    return pos, free


def _on_lattice(
    a: np.ndarray, b: np.ndarray, origin: np.ndarray, voxel: float
) -> tuple[np.ndarray, np.ndarray]:
    """The box [a, b] grown to whole voxels of the lattice that starts at `origin` (the
    interior's corner): the voxels are those of the one grid over the interior, whatever
    box around the object step 1 found, so a coarser step 1 carves the same hull."""
    n0 = np.floor((a - origin) / voxel + 1e-6)
    n1 = np.ceil((b - origin) / voxel - 1e-6)
    return origin + n0 * voxel, origin + np.maximum(n1, n0 + 1) * voxel


def _occupied(pos: np.ndarray, free: np.ndarray, cfg: ConsensusConfig) -> np.ndarray:
    return (pos >= cfg.min_support) & (free <= cfg.free_share * (pos + free))


def _object_points(views: list[ConsensusView], K: Intrinsics, rays: np.ndarray) -> np.ndarray:
    """(N, 3) world points of the views' mask pixels with depth (every 4th row and column)."""
    out = []
    for v in views:
        m = v.mask[::4, ::4] & (v.depth[::4, ::4] > 0)
        if not m.any():
            continue
        pc = rays[::4, ::4][m] * v.depth[::4, ::4][m][:, None]
        T = v.T_world_camera
        out.append(pc @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32))
    return np.concatenate(out) if out else np.zeros((0, 3), np.float32)


def _depth_share(views: list[ConsensusView]) -> float:
    """The share of the views' mask pixels (every 4th row and column) with depth, each view
    counted by its weight: a view its quality rejected (a shadow's band without depth
    taken for object) must not turn a round of an object the sensor sees into one without
    depth."""
    with_depth = total = 0.0
    for v in views:
        m = v.mask[::4, ::4]
        total += v.weight * np.count_nonzero(m)
        with_depth += v.weight * np.count_nonzero(m & (v.depth[::4, ::4] > 0))
    return float(with_depth / total) if total else 0.0


def _region(
    points_world: np.ndarray,
    views: list[ConsensusView],
    K: Intrinsics,
    T_box_world: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    cfg: ConsensusConfig,
    seen: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
    """Step 1: (lo, hi) of the fine grid (box frame) and the coarse hull's cells: around
    the views' object points (2nd to 98th percentile, grown by region_margin_m; no cells)
    when the sensor sees the object (`seen`: most mask pixels have depth); else the box of
    the coarse hull of the masks dilated by a coarse voxel's image, and that hull's
    occupied cells ((nx, ny, nz) bool over the interior [lo, hi], `coarse_voxel_m`); None
    when there is no object at all."""
    m = cfg.region_margin_m
    if seen and len(points_world) >= 20:
        p = points_world @ T_box_world[:3, :3].T.astype(np.float32) + T_box_world[:3, 3]
        a, b = np.percentile(p, [2, 98], axis=0)
        rlo, rhi = np.maximum(a - m, lo), np.minimum(b + m, hi)
        return (rlo, rhi, None) if np.all(rhi > rlo) else None
    cv = cfg.coarse_voxel_m
    pts, shape = _grid(lo, hi, cv)
    # the views' typical depth, which sizes the dilation (a median over every 16th row and
    # column is as good: the coarse hull only bounds where the fine one is carved)
    sub = [v.depth[::16, ::16] for v in views]
    depths = [float(np.median(d[d > 0])) for d in sub if d.any()]
    z_typ = float(np.median(depths)) if depths else 0.5
    r = max(int(np.ceil(0.6 * cv * K.fx / max(z_typ, 0.1))), 1)
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)  # a voxel's square image
    masks = [_dilated(v.mask, kernel, r) for v in views]
    share = max(cfg.free_share, 0.5)
    pos, free = _votes(pts, views, masks, K, T_box_world, cv, cfg, share)
    occ = (pos >= cfg.min_support) & (free <= share * (pos + free))
    if not occ.any():
        return None
    p = pts[occ]
    return np.maximum(p.min(0) - cv, lo), np.minimum(p.max(0) + cv, hi), occ.reshape(shape)


def _near_cells(points: np.ndarray, cells: np.ndarray, origin: np.ndarray, cv: float):
    """(N,) bool: which (N, 3) box-frame points lie in an occupied coarse cell (`cells`,
    the grid of `cv` from `origin`) or one of its 26 neighbours. The fine hull lies inside
    the coarse one (carved with masks dilated by a coarse voxel's image, and a laxer free
    share), a cell's width taken for the difference of the grids."""
    from scipy.ndimage import binary_dilation

    grown = binary_dilation(cells, structure=np.ones((3, 3, 3), bool))
    ijk = np.floor((points - origin.astype(np.float32)) / np.float32(cv)).astype(np.int64)
    ijk = np.clip(ijk, 0, np.array(cells.shape) - 1)
    return grown[ijk[:, 0], ijk[:, 1], ijk[:, 2]]


def _bounds(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(first row, last row, first column, last column) of a (H, W) bool mask; None if
    it is empty."""
    x, y, w, h = cv2.boundingRect(np.ascontiguousarray(mask).view(np.uint8))
    return (y, y + h - 1, x, x + w - 1) if w and h else None


def _grown(
    bounds: tuple[int, int, int, int], r: int, shape: tuple[int, ...]
) -> tuple[slice, slice]:
    """The pixel box `bounds` (first/last row, first/last column) grown by r on every side,
    clipped to an image of `shape`."""
    y0, y1, x0, x1 = (int(b) for b in bounds)
    return np.s_[
        max(y0 - r, 0) : min(y1 + r + 1, shape[0]), max(x0 - r, 0) : min(x1 + r + 1, shape[1])
    ]


def _dilated(mask: np.ndarray, kernel: np.ndarray, r: int) -> np.ndarray:
    """(H, W) bool: mask dilated by kernel (radius r), computed only in the box around the
    mask grown by r (the same result as the whole image, at a fraction of the cost)."""
    out = np.zeros_like(mask, dtype=bool)
    bounds = _bounds(mask)
    if bounds is None:
        return out
    box = _grown(bounds, r, mask.shape)
    out[box] = cv2.dilate(mask[box].astype(np.uint8), kernel) > 0
    return out


def _render(
    centers: np.ndarray,
    T_camera_box: np.ndarray,
    K: Intrinsics,
    voxel: float,
) -> tuple[np.ndarray, tuple[int, int, int, int] | None]:
    """(H, W) float32 depth of the nearest occupied voxel at each pixel (0 = none): voxel
    centers z-buffered and splatted with a square of the voxel's image size; and the
    bounds of its pixels (_bounds; None without any)."""
    H, W = K.height, K.width
    far = np.float32(1e3)
    zimg = np.zeros((H, W), np.float32)
    idx, _, z = _project(centers, T_camera_box, K)
    ok = idx >= 0
    if not ok.any():
        return zimg, None
    idx, z = idx[ok], z[ok].astype(np.float32)
    r = max(int(np.ceil(0.5 * voxel * K.fx / max(float(z.min()), 0.05))), 1)
    rows, cols = np.divmod(idx, W)  # the z-buffer and splat only around the pixels hit
    box = _grown((rows.min(), rows.max(), cols.min(), cols.max()), r, (H, W))
    sub = np.full((box[0].stop - box[0].start, box[1].stop - box[1].start), far, np.float32)
    np.minimum.at(sub.reshape(-1), (rows - box[0].start) * sub.shape[1] + cols - box[1].start, z)
    sub = cv2.erode(sub, np.ones((2 * r + 1, 2 * r + 1), np.uint8))  # beyond the box: far
    sub[sub >= far] = 0.0
    zimg[box] = sub
    y0, y1, x0, x1 = _bounds(sub > 0)  # never None: it holds the pixels hit
    return zimg, (y0 + box[0].start, y1 + box[0].start, x0 + box[1].start, x1 + box[1].start)


def _crop_of(
    views: list[ConsensusView],
    i: int,
    K: Intrinsics,
    hull_bounds: tuple[int, int, int, int] | None,
    points_world: np.ndarray,
    margin: int,
) -> tuple[slice, slice] | None:
    """The pixels of view i where the object can be: the box around its own mask, the
    hull's image (its bounds) and the region's (8, 3) world corners seen from view i."""
    boxes = [_bounds(views[i].mask), hull_bounds]
    boxes = [b for b in boxes if b is not None]
    if len(points_world):  # the region's corners (world frame)
        _, uv, z = _project(points_world, views[i].T_camera_world, K, with_uv=True)
        if np.all(z > 0.02):
            x = np.clip(uv[:, 0], 0, K.width - 1)
            y = np.clip(uv[:, 1], 0, K.height - 1)
            boxes.append((y.min(), y.max(), x.min(), x.max()))
    if not boxes:
        return None
    b = np.array(boxes)
    union = (b[:, 0].min(), b[:, 1].max(), b[:, 2].min(), b[:, 3].max())
    return _grown(union, margin, (K.height, K.width))


def _neighbours(views: list[ConsensusView], which: list[int], n: int) -> list[list[int]]:
    """For each view i of `which`, the n other views whose cameras stand nearest view i's
    (similar sight lines), nearest first."""
    c = np.array([v.T_world_camera[:3, 3] for v in views])
    out = []
    for i in which:
        order = np.argsort(np.linalg.norm(c - c[i], axis=1))
        out.append([int(j) for j in order if j != i][:n])
    return out


def _pixels(crop: tuple[slice, slice], where: np.ndarray, width: int) -> np.ndarray:
    """(n,) flat indices in the whole image of the pixels `where` ((h, w) bool over the
    crop), in row-major order: the pixels' values are then one take from each image (three
    boolean selections over the crop took five times as long)."""
    at = np.flatnonzero(where)
    w = where.shape[1]
    return (at // w + crop[0].start) * width + at % w + crop[1].start


def _in_box(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N,) bool: which (N, 1, 3) float32 points lie in the box [lo, hi] (bounds included,
    compared in float32): OpenCV's inRange, twenty times faster than numpy's six
    comparisons and their reduction."""
    bounds = [tuple(float(x) for x in np.asarray(b, np.float32)) for b in (lo, hi)]
    return cv2.inRange(points, *bounds).ravel() > 0


def _to_world(points: np.ndarray, v: ConsensusView) -> np.ndarray:
    """(n, 3) float32 camera-frame points of view v in the world frame."""
    T = v.T_world_camera
    return points @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)


# A view u's votes on the points of another that it sees (step 3): (n,) float64 object
# and free votes, from u, the points' pixel indices k in u, their depths zs in u, u's
# measured depth dj and mask mj there, the depth tolerance, and the config.
Increment = Callable[..., tuple[np.ndarray, np.ndarray]]


def _surface_increment(u: ConsensusView, k, zs, dj, mj, tol, cfg: ConsensusConfig):
    """u's votes on surface points: object where its mask says so and it sees the point
    (or sees past it: weakly), free where its mask says background; none where its own
    surface hides the point."""
    visible = (dj <= 0) | (np.abs(zs - dj) < tol)
    past = (dj > 0) & (dj >= zs + tol)  # u sees beyond the point: free space for u
    inc_o = u.weight * (mj & visible) + cfg.see_through_weight * u.weight * (mj & past)
    return inc_o, u.weight * (~mj & (visible | past))


def _ray_increment(u: ConsensusView, k, zs, dj, mj, tol, cfg: ConsensusConfig):
    """u's votes on points along a ray, as in step 2: object on its object surface or where
    it has no depth, weakly where its depth did not move (seen through); free where its mask
    says background and the point lies before its surface, or in front of its object's
    surface; behind its own surface: hidden, no vote."""
    has = dj > 0
    before = has & (zs < dj - tol)
    behind = has & (zs > dj + tol)
    if u.background_depth is not None:
        b = np.take(u.background_depth, k)
        moved = has & ((b <= 0) | (dj < b - tol))
    else:
        moved = has
    on = has & ~before & ~behind
    inc_o = u.weight * (mj & (on | ~has)) + cfg.see_through_weight * u.weight * (
        mj & before & ~moved
    )
    return inc_o, u.weight * ((~mj & ~behind) | (mj & before & moved))


def _neighbour_votes(
    views: list[ConsensusView],
    sources: list[tuple[int, np.ndarray]],
    K: Intrinsics,
    cfg: ConsensusConfig,
    increment: Increment,
    votes: list[tuple[np.ndarray, np.ndarray]],
) -> None:
    """Add to votes[t] (object, free; (n,) float32 each) the votes of the `neighbours`
    views nearest source t's view on its (n, 3) world points, for every source (view i,
    points) of the round at once: each view projects the points of every source it is a
    neighbour of in one call, and each source adds its neighbours' votes in their order
    (nearest first), as one view at a time would."""
    ranked = _neighbours(views, [i for i, _ in sources], cfg.neighbours)
    by_target: dict[int, list[int]] = {}
    for t, nbrs in enumerate(ranked):
        if len(sources[t][1]):
            for j in nbrs:
                by_target.setdefault(j, []).append(t)
    got: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    for j, ts in by_target.items():
        u = views[j]
        pw = np.concatenate([sources[t][1] for t in ts]) if len(ts) > 1 else sources[ts[0]][1]
        idx, _, z = _project(pw, u.T_camera_world, K)
        seen = _seen(idx)
        if seen is None:
            continue
        k = idx[seen]
        zs = z[seen]
        dj, mj = np.take(u.depth, k), np.take(u.mask, k)  # (take: flat, faster than a[k])
        inc_o, inc_b = increment(u, k, zs, dj, mj, _tolerance(zs, 0.0, cfg), cfg)
        if isinstance(seen, slice):
            full_o, full_b = inc_o, inc_b
        else:
            full_o = np.zeros(len(pw))
            full_b = np.zeros(len(pw))
            full_o[seen] = inc_o
            full_b[seen] = inc_b
        start = 0
        for t in ts:
            n = len(sources[t][1])
            got[(t, j)] = (full_o[start : start + n], full_b[start : start + n])
            start += n
    for t, nbrs in enumerate(ranked):
        so, sb = votes[t]
        for j in nbrs:
            if (t, j) in got:
                inc_o, inc_b = got[(t, j)]
                so += inc_o
                sb += inc_b


def _surface_votes(
    views: list[ConsensusView],
    tasks: list[tuple[int, tuple[slice, slice], np.ndarray]],
    K: Intrinsics,
    rays: np.ndarray,
    cfg: ConsensusConfig,
) -> list[np.ndarray]:
    """Step 3 for the pixels `where` ((h, w) bool over the crop, all with depth) of each
    task's view i: their surface points projected into the neighbouring views, each voting
    with its mask where it sees the point (or sees past it, or has no depth there), not where
    its own surface hides it; the view's own mask is one more vote. Returns per task the
    decision (n,) bool per pixel of `where`: the view's own value unless the votes against
    it are decisive."""
    sources, votes, owns = [], [], []
    for i, crop, where in tasks:
        v = views[i]
        at = _pixels(crop, where, v.mask.shape[1])
        d = np.take(v.depth, at)
        own = np.take(v.mask, at)
        owns.append(own)
        votes.append((v.weight * own.astype(np.float32), v.weight * (~own).astype(np.float32)))
        sources.append((i, _to_world(np.take(rays.reshape(-1, 3), at, axis=0) * d[:, None], v)))
    _neighbour_votes(views, sources, K, cfg, _surface_increment, votes)
    out = []
    for own, (so, sb) in zip(owns, votes, strict=True):
        total = np.maximum(so + sb, 1e-6)
        # decisive votes only: the view's own mask stays where the others are split
        out.append(np.where(own, sb < cfg.decisive * total, so >= cfg.decisive * total))
    return out


@dataclass
class _RayTask:
    """One view's pixels without depth for the ray vote: own (n,) bool, the ray samples per
    pixel, which samples lie in the region (n * samples,) bool."""

    own: np.ndarray
    samples: int
    inside: np.ndarray | None


def _ray_votes(
    views: list[ConsensusView],
    tasks: list[tuple[int, tuple[slice, slice], np.ndarray, tuple[float, float], tuple]],
    K: Intrinsics,
    rays: np.ndarray,
    cfg: ConsensusConfig,
) -> list[np.ndarray]:
    """Step 3 for the pixels `where` ((h, w) bool over the crop) of each task's view i
    without depth: points along each pixel's ray (every `ray_step_m` between near and far,
    camera z) are projected into the neighbouring views, which vote as in step 2 (object
    where their mask says so and the point lies on their surface or they have no depth,
    free where their mask says background and the point lies before their surface or in
    front of their object's surface, none where it lies behind their surface). The pixel is
    object when some point of its ray gets `min_support` object votes and a `decisive`
    share; it stops being object when every point of its ray gets a decisive share of free
    votes. Only the points inside the region (a task's `region`: T_box_camera and the
    region's min/max corners in the box frame) are tested: the object is in it, so a point
    outside is free. Returns per task (n,) bool per pixel of `where`."""
    sources, votes, rts = [], [], []
    for i, crop, where, (near, far), region in tasks:
        v = views[i]
        at = _pixels(crop, where, v.mask.shape[1])
        own = np.take(v.mask, at)
        zs_ = np.arange(near, far, cfg.ray_step_m, dtype=np.float32)[: cfg.ray_samples]
        if len(own) == 0 or len(zs_) == 0:
            rts.append(_RayTask(own, 0, None))
            sources.append((i, np.zeros((0, 3), np.float32)))
            votes.append((np.zeros(0, np.float32), np.zeros(0, np.float32)))
            continue
        r = np.take(rays.reshape(-1, 3), at, axis=0)  # (n, 3), z = 1
        pts = (r[:, None, :] * zs_[None, :, None]).reshape(-1, 3)  # (n * S, 3) camera frame
        T_box_camera, lo, hi = region
        pb = cv2.transform(pts.reshape(-1, 1, 3), T_box_camera[:3].astype(np.float32))
        inside = _in_box(pb, lo, hi)
        pw = _to_world(pts[inside], v)
        rts.append(_RayTask(own, len(zs_), inside))
        sources.append((i, pw))
        votes.append((np.zeros(len(pw), np.float32), np.zeros(len(pw), np.float32)))
    _neighbour_votes(views, sources, K, cfg, _ray_increment, votes)
    out = []
    for rt, (so, sb) in zip(rts, votes, strict=True):
        if rt.inside is None:
            out.append(rt.own)
            continue
        n, inside = len(rt.own), rt.inside
        total = np.maximum(so + sb, 1e-6)
        obj_at = np.zeros(len(inside), bool)
        obj_at[inside] = (so >= cfg.min_support) & (so >= cfg.decisive * total)
        free_at = np.ones(len(inside), bool)
        free_at[inside] = sb >= cfg.decisive * total
        supported = np.zeros(len(inside), bool)
        supported[inside] = sb >= cfg.min_support
        obj = obj_at.reshape(n, -1).any(axis=1)
        free = free_at.reshape(n, -1).all(axis=1) & supported.reshape(n, -1).any(axis=1)
        out.append(np.where(rt.own, ~free, obj))
    return out


@dataclass
class _Back:
    """One view's step 3 in progress: its consensus over the crop (cons, starting as its
    own mask), which crop pixels have a depth that decides (has) and which of them get the
    surface vote (votes: in a hull round, those near the mask or the hull's image), the vote
    grid (sampled),
    the rays' camera-z range and region (None: the hull's image decides)."""

    out: np.ndarray
    crop: tuple[slice, slice] | None
    zn: np.ndarray | None
    own: np.ndarray | None = None
    has: np.ndarray | None = None
    votes: np.ndarray | None = None  # the pixels of `has` whose surface points are voted on
    cons: np.ndarray | None = None
    sampled: np.ndarray | None = None
    near_far: tuple[float, float] | None = None
    ray_region: tuple | None = None


def _back_start(
    views: list[ConsensusView],
    i: int,
    centers: np.ndarray | None,
    corners: np.ndarray,
    region: tuple[np.ndarray, np.ndarray],
    K: Intrinsics,
    T_box_world: np.ndarray,
    voxel: float,
    cfg: ConsensusConfig,
    use_rays: bool,
) -> _Back:
    v = views[i]
    T_camera_box = v.T_camera_world @ invert(T_box_world)
    near_far = None
    if use_rays:  # camera-z range of the region's corners
        cz = corners @ v.T_camera_world[:3, :3].T.astype(np.float32)
        cz = cz[:, 2] + v.T_camera_world[2, 3]
        if np.all(cz > 0.02):
            near_far = (float(cz.min()), float(cz.max()))
    zn = hull_bounds = None
    if centers is not None:
        if len(centers):
            zn, hull_bounds = _render(centers, T_camera_box, K, voxel)
        else:
            zn = np.zeros_like(v.depth)
    b = _Back(v.mask.copy(), _crop_of(views, i, K, hull_bounds, corners, cfg.crop_margin_px), zn)
    if b.crop is None:
        return b
    b.own = v.mask[b.crop]
    d = v.depth[b.crop]
    b.has = d > 0
    if near_far is not None and v.background_depth is not None:
        # an object pixel whose depth did not move toward the camera: the surface seen may
        # lie behind the object (transparent, or thin and flush): its ray decides, not it
        bg = v.background_depth[b.crop]
        tol = _tolerance(d, 0.0, cfg)
        b.has &= ~(b.own & (bg > 0) & (d >= bg - tol))
    b.votes = b.has
    if zn is not None and cfg.hull_vote_px > 0:
        # a round with a hull: the pixels with depth far from both the view's mask and the
        # hull's image are the surfaces around the object, which no vote turns into it
        r = int(cfg.hull_vote_px)
        near = (b.own | (zn[b.crop] > 0)).astype(np.uint8)
        b.votes = b.has & (cv2.dilate(near, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0)
    b.cons = b.own.copy()
    s = max(int(cfg.vote_step), 1)
    b.sampled = np.zeros_like(b.has)
    b.sampled[::s, ::s] = True
    b.near_far = near_far
    b.ray_region = (T_box_world @ v.T_world_camera, region[0], region[1])
    return b


def _project_back(
    views: list[ConsensusView],
    centers: np.ndarray | None,
    region: tuple[np.ndarray, np.ndarray],
    corners: np.ndarray,
    K: Intrinsics,
    T_box_world: np.ndarray,
    voxel: float,
    rays: np.ndarray,
    cfg: ConsensusConfig,
    use_rays: bool = False,
) -> list[tuple[np.ndarray, float, tuple[slice, slice] | None, np.ndarray | None]]:
    """Step 3, for every view: (H, W) bool, the consensus object as the view sees it, the
    share of it that only the (coarser) hull gives, the crop outside which it is the view's
    own mask, and the hull's depth image in the view (None without a hull). Pixels with
    depth by the neighbouring views' vote on their surface point, first on every
    `vote_step`-th pixel, then on every pixel near a sample that changed; pixels without
    depth where an occupied voxel projects (without a hull: the view's own mask). region:
    its min/max corners (box frame), corners: its eight corners (world frame). The views
    vote together, pass by pass (_neighbour_votes)."""
    backs = [
        _back_start(views, i, centers, corners, region, K, T_box_world, voxel, cfg, use_rays)
        for i in range(len(views))
    ]
    live = [(i, b) for i, b in enumerate(backs) if b.crop is not None]
    s = max(int(cfg.vote_step), 1)
    grow = np.ones((2 * s - 1, 2 * s - 1), np.uint8)

    def surface(items: list[tuple[int, _Back, np.ndarray]]) -> None:
        decided = _surface_votes(views, [(i, b.crop, w) for i, b, w in items], K, rays, cfg)
        for (_, b, w), dec in zip(items, decided, strict=True):
            b.cons[w] = dec

    def ray(items: list[tuple[int, _Back, np.ndarray]]) -> None:
        tasks = [(i, b.crop, w, b.near_far, b.ray_region) for i, b, w in items]
        for (_, b, w), dec in zip(items, _ray_votes(views, tasks, K, rays, cfg), strict=True):
            b.cons[w] = dec

    def near_changes(items, rest) -> list[tuple[int, _Back, np.ndarray]]:
        """The pixels (of rest(b)) off the grid near a sample whose decision changed."""
        out = []
        for i, b, w in items:
            changed = (b.cons != b.own) & w
            if changed.any() and s > 1:
                near = cv2.dilate(changed.astype(np.uint8), grow) > 0
                out.append((i, b, rest(b) & near & ~b.sampled))
        return out

    # pixels with depth: their surface points, on the grid first, then near what changed
    items = [(i, b, b.votes & b.sampled) for i, b in live]
    surface(items)
    surface(near_changes(items, lambda b: b.votes))
    # pixels without depth: their rays, the same way
    items = [(i, b, ~b.has & b.sampled) for i, b in live if b.near_far is not None]
    ray(items)
    ray(near_changes(items, lambda b: ~b.has))
    out = []
    for b in backs:
        if b.crop is None:
            out.append((b.out, 0.0, None, b.zn))
            continue
        if b.near_far is None and b.zn is not None:
            np.copyto(b.cons, b.zn[b.crop] > 0, where=~b.has)
        b.out[b.crop] = b.cons
        n = np.count_nonzero(b.cons)
        out.append((b.out, float(np.count_nonzero(b.cons & ~b.has) / max(n, 1)), b.crop, b.zn))
    return out


def _apply(
    mask: np.ndarray,
    projected: np.ndarray,
    accepted: bool,
    cfg: ConsensusConfig,
    crop: tuple[slice, slice],
) -> np.ndarray:
    """Step 4: the view's mask with the consensus taken over where they disagree over a
    region at least `min_change_px` large and wider than the edge band (an opening); a view
    its own quality accepted gives way only to larger, thicker disagreements (a grazing
    view's sharp sliver is better than any projection of it)."""
    full = mask.copy()
    mask, projected = mask[crop], projected[crop]
    out = full[crop]  # a view: changes land in `full`
    r = cfg.accepted_open_px if accepted else 1
    min_px = cfg.accepted_min_change_px if accepted else cfg.min_change_px
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    # a rejected view that holds little of the object has no edge band to protect: what the
    # consensus adds there is taken whole (an opening would erase a sliver seen edge-on)
    bare = not accepted and np.count_nonzero(mask) < cfg.bare_share * np.count_nonzero(projected)
    for diff, value in ((projected & ~mask, True), (mask & ~projected, False)):
        if np.count_nonzero(diff) < min_px:
            continue  # no region of it can be min_px large
        d8 = diff.astype(np.uint8)
        if value and bare:
            core = d8
        else:
            core = cv2.morphologyEx(d8, cv2.MORPH_OPEN, k)
            core = (cv2.dilate(core, k) & d8).astype(np.uint8)
        n, lab, st, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
        big = np.nonzero(st[1:, cv2.CC_STAT_AREA] >= min_px)[0] + 1
        if len(big):
            out[np.isin(lab, big)] = value
    return full


def _close_gaps(
    mask: np.ndarray, hull_depth: np.ndarray, crop: tuple[slice, slice], K: Intrinsics, gap_m: float
) -> np.ndarray:
    """Step 4 of a hull round: the gaps of the view's mask (a closing `gap_m` wide at the
    object's depth, and what it encloses) taken in where the hull projects too. A
    transparent object seen against a surface of its own tint leaves blotches the view
    could not tell from the background; the hull holds every view's silhouette, so what
    both the closing and the hull claim is the object, and a real concavity that another
    view sees through is carved out of the hull and stays open."""
    m, zn = mask[crop], hull_depth[crop]
    z = zn[m & (zn > 0)]
    if gap_m <= 0 or len(z) < 20:
        return mask
    r = int(np.ceil(gap_m * K.fx / max(float(np.median(z)), 0.05)))
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)  # a square: OpenCV runs it as two 1-D passes
    # the closing adds pixels up to r from the mask and looks r further: in the box 2r
    # around the mask (clipped to the crop) it is the crop's, fill_holes' border included
    box = _grown(_bounds(m), 2 * r, m.shape)  # m has pixels: z holds some
    closed = fill_holes(cv2.morphologyEx(m[box].astype(np.uint8), cv2.MORPH_CLOSE, k) > 0)
    out = mask.copy()
    out[crop][box] |= closed & (zn[box] > 0)
    return out


def round_consensus(
    views: list[ConsensusView],
    K: Intrinsics,
    T_world_box: np.ndarray,
    box: np.ndarray,
    cfg: ConsensusConfig,
) -> ConsensusResult:
    """The round's views corrected by their 3D consensus (see the module docstring).
    box: (2, 3) min/max corners, in the frame T_world_box, of where the object can be (the
    workcell interior). Views with an empty mask still vote (free space)."""
    t0 = time.perf_counter()
    c0 = time.process_time()
    T_box_world = invert(np.asarray(T_world_box, np.float64))
    lo, hi = np.asarray(box[0], np.float64), np.asarray(box[1], np.float64)
    H, W = K.height, K.width
    rays = _rays(K)
    obj_world = _object_points(views, K, rays)
    # an object the sensor sees (most mask pixels with depth): its pixels without depth
    # (edges, a thin object seen edge-on) are tested ray by ray; an object without depth
    # return gets the voxel hull, which corrects a view only where it is mostly not needed
    depth_share = _depth_share(views)
    seen = depth_share >= cfg.rays_min_depth_share
    region = _region(obj_world, views, K, T_box_world, lo, hi, cfg, seen)
    accepted = sum(v.accepted for v in views)
    if sum(v.weight for v in views) < cfg.min_accepted_share * len(views):
        region = None  # a round most of whose views failed: no consensus to trust
    use_rays = cfg.rays and seen
    voxel = cfg.voxel_m
    occ_n = carved_n = 0
    if region is None:
        projected = [np.zeros((H, W), bool) for _ in views]
        hull_share = [0.0] * len(views)
        crops = [None] * len(views)
        hulls = [None] * len(views)
        grid_shape: tuple[int, ...] = (0, 0, 0)
    else:
        flo, fhi, cells = region
        T_world_box_ = np.asarray(T_world_box, np.float64)
        corners = box_corners(flo, fhi) @ T_world_box_[:3, :3].T + T_world_box_[:3, 3]
        corners = corners.astype(np.float32)
        centers = None
        grid_shape = (0, 0, 0)
        if cfg.hull and not use_rays:
            pts, grid_shape = _grid(*_on_lattice(flo, fhi, lo, voxel), voxel)
            if cells is not None:  # only the coarse hull's cells are carved finely
                pts = pts[_near_cells(pts, cells, lo, cfg.coarse_voxel_m)]
            carved_n = len(pts)
            masks = [v.mask for v in views]
            pos, free = _votes(pts, views, masks, K, T_box_world, voxel, cfg)
            occ_flat = _occupied(pos, free, cfg)
            occ_n = int(occ_flat.sum())
            centers = pts[occ_flat]
        back = _project_back(
            views, centers, (flo, fhi), corners, K, T_box_world, voxel, rays, cfg, use_rays
        )
        projected = [b[0] for b in back]
        hull_share = [b[1] for b in back]
        crops = [b[2] for b in back]
        hulls = [b[3] for b in back]
    masks_out, stats = [], []
    for v, p, hs, crop, zn in zip(views, projected, hull_share, crops, hulls, strict=True):
        # a projection made mostly by the hull (an object without depth: the coarse part)
        # does not correct the view; outside its crop the projection is the view's mask
        before = int(np.count_nonzero(v.mask))
        if crop is None:
            new, inter, union = v.mask.copy(), before, before
        else:
            m, q = v.mask[crop], p[crop]
            rest = before - int(np.count_nonzero(m))
            inter = rest + int(np.count_nonzero(m & q))
            union = rest + int(np.count_nonzero(m | q))
            if not use_rays and hs > cfg.max_hull_share:
                new = v.mask.copy()
            else:
                new = _apply(v.mask, p, v.accepted, cfg, crop)
            if zn is not None:
                new = _close_gaps(new, zn, crop, K, cfg.gap_close_m)
        after = int(np.count_nonzero(new))
        changed = (
            crop is not None
            and after != before
            or crop is not None
            and np.any(new[crop] != v.mask[crop])
        )
        added = int(np.count_nonzero(new[crop] & ~v.mask[crop])) if changed else 0
        stats.append(
            {
                "pixels_before": before,
                "pixels_after": after,
                "added": added,
                "removed": before + added - after,
                "agreement": round(inter / union, 4) if union else 1.0,
                "without_depth": round(hs, 3),
                # False: the round had nothing to compare this view with (no consensus
                # region: most views failed, or the object is nowhere); agreement is then 1
                # by definition and must not vouch for the view
                "judged": crop is not None,
            }
        )
        masks_out.append(new)
    round_stats = {
        "views": len(views),
        "accepted_views": accepted,
        "voxel_m": voxel,
        "grid": list(grid_shape),
        "carved_voxels": carved_n,
        "occupied_voxels": occ_n,
        "without_depth": "rays" if use_rays else "voxel hull",
        "depth_share": round(depth_share, 3),
        "ms": round((time.perf_counter() - t0) * 1000, 2),
        "cpu_ms": round((time.process_time() - c0) * 1000, 2),
    }
    return ConsensusResult(masks_out, projected, stats, round_stats)
