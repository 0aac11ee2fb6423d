"""The region of interest: the image pixels through which the workcell interior is seen.
Only what lies inside the interior can be foreground; changes outside it (a neighbouring
tote, a person, cables, the rack) never become labels.

- With a known interior box (workcell pose and size, or a pre-scanned model): the pixels
  whose ray passes through the keep box (`box_roi`).
- Without one: the background frame's own surface bounds it (`surface_roi`): the smooth
  surface the camera looks at (the connected valid-depth region under the image center,
  split from the rest of the world at depth discontinuities, with its holes filled), and
  within it the recess under the image center (`recess_roi`): a tote or a bin is a cavity
  with its rim nearer on every side, and the shelf face or bench around it, where a cable
  may hang or a box appear, is not in it.
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING

import cv2
import numpy as np

from robot_io.poses import invert
from robot_io.types import Intrinsics

if TYPE_CHECKING:
    from labeler.background import BackgroundModel

# A depth step between neighbouring pixels larger than this share of the range (plus an
# absolute floor) is a discontinuity, not a surface: a wall seen 2 deg from edge-on at 600 px
# focal length still changes by only 1.7 % of the range per pixel, an occluding edge by
# far more (the tote's rim above the floor beside it: 20 cm at 70 cm).
SURFACE_JUMP_REL = 0.03
SURFACE_JUMP_M = 0.01
# gaps in the background surface narrower than this (px at 640 wide) are bridged: streaks
# of missing depth along a wall are part of the workcell, not a way out of it
SURFACE_GAP_PX = 15
# the recess: pixels with a surface at least RECESS_M nearer on every side of them (in each
# of the four image quadrants around them: `enclosing_depth`), 3 cm standing for a rim
# above a floor well beyond the sensor's noise; RECESS_GROW_PX (at 640 wide) more around
# it, for objects that stand out of the opening. Found on a 1/RECESS_STEP image.
RECESS_M = 0.03
RECESS_GROW_PX = 16
RECESS_STEP = 8


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the box [lo, hi]."""
    return np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )


def box_roi(
    lo: np.ndarray, hi: np.ndarray, T_box_camera: np.ndarray, K: Intrinsics
) -> np.ndarray | None:
    """(H, W) bool: pixels whose ray passes through the box [lo, hi] (box frame), or None
    when the box lies wholly behind the camera.

    A pinhole camera sees a box as the convex hull of its projected corners (when all of them
    are in front of it); otherwise (a corner behind the camera, lens distortion) each pixel's
    ray is tested against the box (slab test)."""
    T_camera_box = invert(T_box_camera)
    c = box_corners(lo, hi) @ T_camera_box[:3, :3].T + T_camera_box[:3, 3]
    if np.all(c[:, 2] <= 0.0):
        return None
    if not K.distorted and np.all(c[:, 2] > 0.01):
        uv = np.clip(K.project(c), -1e4, 1e4).astype(np.int32)
        roi = np.zeros((K.height, K.width), np.uint8)
        cv2.fillConvexPoly(roi, cv2.convexHull(uv), 1)
        return roi > 0
    # rays in the box frame: origin o, direction R d for every pixel's d = (x, y, 1)
    d = _ray_dirs(K) @ T_box_camera[:3, :3].T
    o = T_box_camera[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    return ((tmax >= np.maximum(tmin, 0.0)) & (tmax > 0)).reshape(K.height, K.width)


@lru_cache(maxsize=8)
def _ray_dirs(K: Intrinsics) -> np.ndarray:
    return K.rays().reshape(-1, 3)


def project_roi(
    model: BackgroundModel, T_world_camera: np.ndarray, K: Intrinsics, T_corr: np.ndarray
) -> np.ndarray | None:
    """(H, W) bool: the image of the model's keep box at the frame's pose, with the workcell
    moved by the ICP correction (T_corr maps frame points onto the model). None when the box
    lies behind the camera."""
    T_box_camera = T_corr @ model.T_workcell_world @ T_world_camera
    return box_roi(model.keep_box[0], model.keep_box[1], T_box_camera, K)


def surface_roi(depth: np.ndarray) -> np.ndarray | None:
    """(H, W) bool: the background surface the camera looks at, from a background depth
    image (m, 0 = no return) alone; None when it has no valid depth near the center.

    Neighbouring pixels are joined unless the depth jumps between them (SURFACE_JUMP_*);
    the component holding most of the central half of the image is the workcell; gaps of up
    to SURFACE_GAP_PX are bridged and enclosed holes (no return, occluding edges inside the
    workcell) filled. Where the view shows a recess under its center (`recess_roi`), the
    workcell is the recess but for the other surfaces in it (beyond the rim, a neighbouring
    tote, SURFACE_GAP_PX squared or larger): its holes, depth steps and small islands are
    the workcell's wherever they lie, also where they run out of the image."""
    H, W = depth.shape
    z = depth
    valid = z > 0
    near = np.minimum(z[:, 1:], z[:, :-1])
    jx = np.abs(np.diff(z, axis=1)) > np.maximum(SURFACE_JUMP_M, SURFACE_JUMP_REL * near)
    near = np.minimum(z[1:], z[:-1])
    jy = np.abs(np.diff(z, axis=0)) > np.maximum(SURFACE_JUMP_M, SURFACE_JUMP_REL * near)
    edge = np.zeros((H, W), bool)
    edge[:, 1:] |= jx
    edge[:, :-1] |= jx
    edge[1:] |= jy
    edge[:-1] |= jy
    n, lab, st, _ = cv2.connectedComponentsWithStats(
        (valid & ~edge).astype(np.uint8), connectivity=4
    )
    central = np.bincount(lab[H // 4 : 3 * H // 4, W // 4 : 3 * W // 4].ravel(), minlength=n)
    central[0] = 0
    if n <= 1 or central.max() == 0:
        return None
    main = int(np.argmax(central))
    m = (lab == main).astype(np.uint8)
    gap = max(int(round(SURFACE_GAP_PX * W / 640)), 1) | 1
    m = cv2.morphologyEx(
        m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (gap, gap))
    )
    surface = _fill_enclosed(m > 0)
    recess = recess_roi(depth)
    if recess is None:
        return surface
    # in a recess, only another surface of its own (a neighbouring tote's, the floor beyond
    # the rim) is not the workcell: the lost returns, depth steps and islands a wall breaks
    # into are, also where they run out of the image and no closing or filling encloses them
    big = st[:, cv2.CC_STAT_AREA] >= gap * gap
    big[[0, main]] = False
    return recess & (surface | ~big[lab])


def recess_roi(depth: np.ndarray) -> np.ndarray | None:
    """(H, W) bool: the cavity under the image center in a background depth image (m, 0 =
    no return), grown by RECESS_GROW_PX, its holes filled; None when the view shows none (a
    flat or tilted surface: nothing narrows the workcell down).

    A cavity's pixels have their rim nearer on every side (`enclosing_depth`), however much
    of the view the cavity fills and wherever the image cuts it: a window of a set share of
    the image could not bridge a tote that fills the view, and counted the far side of a
    tilted table as a recess. Pixels without a return that reach the image border are the
    cavity's where their nearest return is (a band of lost depth along the border)."""
    H, W = depth.shape
    s = RECESS_STEP
    d = depth[s // 2 :: s, s // 2 :: s].copy()
    valid = d > 0
    if not valid.any():
        return None
    d[~valid] = float(d[valid].max())  # a hole is no nearer surface
    deep = (d - enclosing_depth(d) > RECESS_M) & valid
    band = ~_fill_enclosed(valid)  # the holes that reach the image border
    if band.any():
        # where the returns are lost out to the image border (a stereo camera's band on the
        # left, a depth field narrower than the colour one), the recess goes on as far as
        # its nearest return: a floor runs out of the image, a rim stays a rim
        _, nearest = cv2.distanceTransformWithLabels(
            valid.view(np.uint8) ^ 1, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
        )
        deep[band] = deep[valid][nearest[band] - 1]  # labels number the returns in raster order
    deep = deep.view(np.uint8)
    n, lab = cv2.connectedComponents(deep, connectivity=8)
    h, w = deep.shape
    central = np.bincount(lab[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4].ravel(), minlength=n)
    central[0] = 0
    if n <= 1 or central.max() == 0:
        return None
    m = (lab == int(np.argmax(central))).astype(np.uint8)
    grow = 2 * max(int(round(RECESS_GROW_PX * W / 640 / s)), 1) + 1
    m = cv2.dilate(m, np.ones((grow, grow), np.uint8))
    return _fill_enclosed(cv2.resize(m, (W, H), interpolation=cv2.INTER_NEAREST) > 0)


def enclosing_depth(d: np.ndarray) -> np.ndarray:
    """(h, w): for each pixel, the farthest of the four nearest depths of the image parts
    above-left, above-right, below-left and below-right of it (its own row and column in
    each): a surface nearer than this lies on every side of the pixel. (A grey-level opening
    whose window outgrows the image, the image's outside seeing nothing.)"""

    def nearest_up_left(a: np.ndarray) -> np.ndarray:
        return np.minimum.accumulate(np.minimum.accumulate(a, axis=0), axis=1)

    quadrants = ((), (0,), (1,), (0, 1))  # the axes flipped to turn each into the up-left one
    return np.maximum.reduce([np.flip(nearest_up_left(np.flip(d, f)), f) for f in quadrants])


def _fill_enclosed(mask: np.ndarray) -> np.ndarray:
    """The mask with every region it encloses (not touching the image border) filled."""
    H, W = mask.shape
    n, lab, st, _ = cv2.connectedComponentsWithStats((~mask).astype(np.uint8), connectivity=4)
    x, y, w, h = (st[:, i] for i in range(4))
    hole = ~((x == 0) | (y == 0) | (x + w == W) | (y + h == H))
    hole[0] = False
    return mask | hole[lab]
