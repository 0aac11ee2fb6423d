"""The background spread: how far the same wall lies in different views of the empty workcell.

Every background view sees the workcell from a known pose. With a right hand-eye (and
intrinsics, and depth scale) the walls of all views coincide; a camera mount that is off
by d (tool frame) moves every view by d turned by that view's tool rotation, so views of
different orientation disagree. Two figures come out of one set of wall matches:

- the spread: for pairs of overlapping views, the translation that best moves one view's
  points onto the other's surfaces (point-to-plane least squares, in the directions the
  surfaces pin down); its largest and median length over the pairs, in mm;
- the mount offset: the one translation of the camera on the flange (tool frame) that makes
  all views agree best (the same matches, one linear least-squares problem). A wrong
  hand-eye shows here at its full size even when the views differ by only ~10 degrees (a
  mount error d shows between two views as at most 2 sin(a/2) |d| in the spread, where a
  is the angle between their tool orientations).

    s = background_spread(clouds, views, T_world_tool_list)
    if s.warnings(): ...   # e.g. "the views agree best with the camera 4.8 mm off ..."
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from robot_io.poses import invert, make_pose, rotation_angle

SPREAD_WARN_MM = 1.0  # pairwise disagreement left after the mount offset that is warned about
MOUNT_WARN_MM = 2.0  # implied mount offset warned about (a hand-eye to redo)
VOXEL_M = 0.008  # surface cell size the views are thinned to
SURFACE_POINTS_PER_CELL = 2
NEIGHBOURS = 8
MATCH_M = 0.006
MIN_OVERLAP = 200  # matched points two views must share for their pair to count
# A camera step d along a direction moves matched points of two views apart by about
# lever * |d|, lever ~ 2 sin(a/2) for views whose orientations differ by a about an axis
# across d; directions with a smaller RMS lever than this (< ~0.6 deg) are not estimated.
MIN_LEVER = 0.01
PAIRS_PER_VIEW = 4  # each view is compared with the views whose orientation differs most
SAME_SURFACE_COS = np.cos(np.deg2rad(15.0))
QUERY_POINTS = 2000  # points of a view matched against another's surface (evenly subsampled)


@dataclass
class Spread:
    """Figures in mm; pairs: {"views", "mm", "points"} per compared pair (before the mount
    offset); mount_offset_mm: (3,) tool-frame translation of the camera that makes the views
    agree best (None without tool poses); after_*: the spread once it is applied."""

    max_mm: float
    median_mm: float
    worst: tuple[int, int] | None
    pairs: list[dict[str, Any]] = field(default_factory=list)
    mount_offset_mm: np.ndarray | None = None
    mount_directions: int = 0  # how many directions of the offset the views pin down (0-3)
    after_max_mm: float | None = None
    after_median_mm: float | None = None

    @property
    def mount_offset_norm_mm(self) -> float:
        return 0.0 if self.mount_offset_mm is None else float(np.linalg.norm(self.mount_offset_mm))

    def warnings(
        self, mount_bound_mm: float = MOUNT_WARN_MM, spread_bound_mm: float = SPREAD_WARN_MM
    ) -> list[str]:
        """What is wrong, one line each (empty when the figures are within the bounds)."""
        out = []
        if self.mount_offset_mm is not None and self.mount_offset_norm_mm > mount_bound_mm:
            d = np.round(self.mount_offset_mm, 1).tolist()
            out.append(
                f"hand-eye: the background views agree best with the camera "
                f"{self.mount_offset_norm_mm:.1f} mm off its hand-eye mount ({d} mm in the tool "
                f"frame; bound {mount_bound_mm:.1f} mm)"
            )
        left = self.after_max_mm if self.after_max_mm is not None else self.max_mm
        if left > spread_bound_mm:
            out.append(
                f"the walls of views {self.worst} lie {left:.1f} mm apart (bound "
                f"{spread_bound_mm:.1f} mm), more than a mount offset explains: check the "
                "intrinsics (camera file) and the depth scale"
            )
        return out

    def describe(self) -> str:
        text = (
            f"background spread: the same walls lie up to {self.max_mm:.2f} mm apart in "
            f"different views (median {self.median_mm:.2f} mm over {len(self.pairs)} pairs)"
        )
        if self.mount_offset_mm is not None:
            text += (
                f"; they agree best with the camera {self.mount_offset_norm_mm:.2f} mm off "
                f"its hand-eye mount (then {self.after_max_mm:.2f} mm apart)"
            )
            if self.mount_directions < 3:
                text += (
                    f"; the views' orientations pin down {self.mount_directions} of the 3 "
                    "directions of a mount error"
                )
        return text

    def to_dict(self) -> dict[str, Any]:
        return {
            "max_mm": self.max_mm,
            "median_mm": self.median_mm,
            "worst": list(self.worst) if self.worst else None,
            "mount_offset_mm": None
            if self.mount_offset_mm is None
            else np.asarray(self.mount_offset_mm).tolist(),
            "mount_directions": self.mount_directions,
            "after_max_mm": self.after_max_mm,
            "after_median_mm": self.after_median_mm,
            "pairs": self.pairs,
        }


def _prepare(points: np.ndarray, voxel: float, rng: np.random.Generator):
    """(M, 3) points and (M, 3) unit normals (Open3D, 20 neighbours) of one view, evenly
    thinned to about one point per voxel-sized cell of surface. Thinned, not voxel-averaged:
    averaging inside a voxel grid biases a noisy surface toward the voxel centers by up to
    the noise, differently in every view."""
    import open3d as o3d

    pts = np.asarray(points, np.float64)
    ijk = np.floor(pts / voxel).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 1
    cells = len(np.unique((ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]))
    if len(pts) > SURFACE_POINTS_PER_CELL * cells:
        pts = pts[rng.choice(len(pts), SURFACE_POINTS_PER_CELL * cells, replace=False)]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=20))
    return pts, np.asarray(pc.normals)


def _solve(H: np.ndarray, g: np.ndarray, rel: float = 0.02, floor: float = 0.0) -> np.ndarray:
    """Least-squares step -H^-1 g in the directions H pins down (eigenvalue >= rel * max
    and >= floor)."""
    w, V = np.linalg.eigh(H)
    if w.max() <= 0:
        return np.zeros(len(g))
    good = (w > rel * w.max()) & (w > floor)
    return -(V[:, good] @ ((V[:, good].T @ g) / w[good]))


@dataclass
class _Match:
    i: int  # view of the surface
    j: int  # view of the points
    p: np.ndarray  # (n, 3) points of view j
    q: np.ndarray  # (n, 3) their nearest surface points of view i
    n: np.ndarray  # (n, 3) normals there


def _match(p: np.ndarray, np_: np.ndarray, q: np.ndarray, nq: np.ndarray, tree: cKDTree,
           i: int, j: int, match: float) -> _Match | None:  # fmt: skip
    """Points p (normals np_) of view j matched to view i's surface: the centroid of the
    NEIGHBOURS nearest points of view i within `match` (the local surface, its noise averaged
    out) and the normal there; normals within SAME_SURFACE_COS of each other (not across a
    corner or onto another surface); residual outliers (3 MAD) dropped."""
    step = max(1, len(p) // QUERY_POINTS)
    p, np_ = p[::step], np_[::step]
    d, idx = tree.query(p, k=NEIGHBOURS, distance_upper_bound=match)
    ok = np.isfinite(d).sum(axis=1) >= NEIGHBOURS // 2 + 1
    near = idx[ok, 0]
    ok[ok] &= np.abs(np.einsum("ij,ij->i", np_[ok], nq[near])) > SAME_SURFACE_COS
    if ok.sum() < MIN_OVERLAP:
        return None
    valid = np.isfinite(d[ok])
    nb = np.where(valid, idx[ok], idx[ok, :1])  # missing neighbours: the nearest one again
    w = valid.astype(np.float64)
    qq = np.einsum("nk,nkd->nd", w, q[nb]) / w.sum(axis=1, keepdims=True)
    pp, nn = p[ok], nq[idx[ok, 0]]
    r = np.einsum("ij,ij->i", nn, pp - qq)
    med = np.median(r)
    keep = np.abs(r - med) < 3.0 * 1.4826 * np.median(np.abs(r - med)) + 1e-4
    return _Match(i, j, pp[keep], qq[keep], nn[keep])


def _pair_translation(m: _Match) -> np.ndarray:
    """(3,) translation of view j's points onto view i's surfaces."""
    r = np.einsum("ij,ij->i", m.n, m.p - m.q)
    return _solve(m.n.T @ m.n, m.n.T @ r)


def _choose_pairs(rotations: list[np.ndarray], boxes: list[np.ndarray]) -> list[tuple[int, int]]:
    """For every view, the PAIRS_PER_VIEW views whose bounding boxes overlap its own and
    whose orientation differs most (unordered pairs, each once)."""
    n = len(rotations)
    pairs = set()
    for j in range(n):
        cand = []
        for i in range(n):
            if i == j or np.any(boxes[i][0] > boxes[j][1]) or np.any(boxes[j][0] > boxes[i][1]):
                continue
            cand.append((rotation_angle(make_pose(rotations[i]), make_pose(rotations[j])), i))
        for _, i in sorted(cand, reverse=True)[:PAIRS_PER_VIEW]:
            pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


def _move(points: np.ndarray, normals: np.ndarray, T_world_tool: np.ndarray, d: np.ndarray):
    """Points and normals of a view whose camera is moved by d (tool frame)."""
    M = T_world_tool @ make_pose(t=d) @ invert(T_world_tool)
    return points @ M[:3, :3].T + M[:3, 3], normals


def background_spread(
    clouds: Sequence[np.ndarray],
    views: Sequence[int] | None = None,
    T_world_tool: Sequence[np.ndarray | None] | None = None,
    voxel: float = VOXEL_M,
    match: float = MATCH_M,
    iterations: int = 3,
) -> Spread:
    """The spread of per-view clouds, each (N_i, 3) points in the world frame (m) of one
    background view; views: their ids (default 0..n-1); T_world_tool: each view's (4, 4)
    tool pose as the arm reported it, for the mount offset (None: spread only)."""
    views = list(range(len(clouds))) if views is None else list(views)
    rng = np.random.default_rng(0)
    prepared = [_prepare(c, voxel, rng) for c in clouds if len(c)]
    views = [v for v, c in zip(views, clouds, strict=True) if len(c)]
    tools = None
    if T_world_tool is not None:
        kept = [T for T, c in zip(T_world_tool, clouds, strict=True) if len(c)]
        tools = None if any(T is None for T in kept) else [np.asarray(T, float) for T in kept]
    if len(prepared) < 2:
        return Spread(0.0, 0.0, None, [])
    rot = [T[:3, :3] for T in tools] if tools else [np.eye(3)] * len(prepared)
    boxes = [np.array([p.min(0) - match, p.max(0) + match]) for p, _ in prepared]
    if tools is None:  # without orientations: every overlapping pair
        pairs = [(i, j) for i in range(len(prepared)) for j in range(i + 1, len(prepared))]
    else:
        pairs = _choose_pairs(rot, boxes)
    trees = {i: cKDTree(prepared[i][0]) for i in {i for i, _ in pairs}}
    matches = []
    for i, j in pairs:
        m = _match(*prepared[j], *prepared[i], trees[i], i, j, match)
        if m is not None:
            matches.append(m)
    if not matches:
        return Spread(0.0, 0.0, None, [])
    records = [
        {"views": [views[m.i], views[m.j]], "mm": float(np.linalg.norm(_pair_translation(m))) * 1000,
         "points": int(len(m.p))}
        for m in matches
    ]  # fmt: skip
    worst = max(records, key=lambda r: r["mm"])
    spread = Spread(
        worst["mm"],
        float(np.median([r["mm"] for r in records])),
        (worst["views"][0], worst["views"][1]),
        records,
    )
    if tools is None:
        return spread
    d = np.zeros(3)
    directions = 0
    for it in range(iterations):
        if it:  # re-match with the views moved by the current offset
            moved = [_move(p, n, T, d) for (p, n), T in zip(prepared, tools, strict=True)]
            trees = {i: cKDTree(moved[i][0]) for i in trees}
            matches = [
                m for i, j in pairs
                if (m := _match(*moved[j], *moved[i], trees[i], i, j, match)) is not None
            ]  # fmt: skip
        H, g, count = np.zeros((3, 3)), np.zeros(3), 0
        for m in matches:
            count += len(m.p)
            # residual n.(p - q) changes by n.(R_j - R_i) step for a camera step in the tool frame
            J = m.n @ (rot[m.j] - rot[m.i])
            r = np.einsum("ij,ij->i", m.n, m.p - m.q)
            H += J.T @ J
            g += J.T @ r
        step = _solve(H, g, rel=0.0, floor=MIN_LEVER**2 * count)
        directions = int(np.sum(np.linalg.eigvalsh(H) > MIN_LEVER**2 * count))
        d = d + step
        if np.linalg.norm(step) < 1e-5:
            break
    moved = [_move(p, n, T, d) for (p, n), T in zip(prepared, tools, strict=True)]
    after = []
    for i, j in pairs:
        m = _match(*moved[j], *moved[i], cKDTree(moved[i][0]), i, j, match)
        if m is not None:
            after.append(float(np.linalg.norm(_pair_translation(m))) * 1000)
    spread.mount_offset_mm = d * 1000
    spread.mount_directions = directions
    spread.after_max_mm = max(after) if after else 0.0
    spread.after_median_mm = float(np.median(after)) if after else 0.0
    return spread
