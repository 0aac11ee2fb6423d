"""Motion compensation of the background frame: after ICP found that the workcell moved,
re-project the background frame along that motion so the 2D pipeline compares like with
like (an image warp cannot model the parallax of a 3D motion)."""

from __future__ import annotations

import functools

import cv2
import numpy as np

from labeler.background import BackgroundModel
from labeler.pipeline3d import camera_points
from labeler.prescanned import render_background
from robot_io.poses import invert
from robot_io.types import RGBDFrame


def compensate_background(
    background: RGBDFrame, frame: RGBDFrame, model: BackgroundModel, T_corr: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The background frame as it would look after the workcell moved by the ICP correction
    (T_corr maps the frame's points onto the model, so the workcell moved by inv(T_corr)):
    each background pixel's point is moved and projected into the frame's camera; the
    background image is resampled along that flow (backward map x - flow(x)). Returns the
    color, the depth, (H, W) bool `unseen`: frame pixels the background says nothing about
    (no background point maps to them, or they lie beside a depth step), (H, W) bool
    `hidden`: frame pixels whose resampled surface lies behind a nearer moved background
    point (hidden_behind), and (H, W) bool `uncovered`: the frame pixels no background point
    maps to (fill_behind_edges)."""
    K = background.intrinsics
    H, W = K.height, K.width
    cam, _, _ = camera_points(background.depth, K)
    T = (
        invert(frame.T_world_camera)
        @ model.T_world_workcell
        @ invert(T_corr)
        @ model.T_workcell_world
        @ background.T_world_camera
    )
    p = cv2.transform(cam, T[:3].astype(np.float32)).reshape(-1, 3)
    p[:, 2] = np.maximum(p[:, 2], 1e-6)
    uv = K.project(p)
    u, v = uv[:, 0], uv[:, 1]
    # the flow (each point's new pixel minus its old one, in float64 as projected) on the
    # pixel grid, by the valid-depth mask (the order of camera_points' indices): cheaper than
    # splitting the indices into rows and columns and scattering into each channel
    valid = background.depth > 0
    flow = np.empty((H, W, 2), np.float32)
    grids = _pixel_grid(W, H, np.float64)
    for c, (moved, grid) in enumerate(zip((u, v), grids, strict=True)):
        at = grid.copy()  # pixels without a point: their own coordinate, a flow of 0
        at[valid] = moved
        at -= grid
        flow[..., c] = at
    wg = valid.astype(np.float32)
    newz = np.zeros((H, W), np.float32)
    newz[valid] = p[:, 2]
    # fill the flow into depth holes: normalised box filter at quarter resolution (the flow
    # is 0 where the weight is, so it is its own weighted flow)
    small = (W // 4, H // 4)
    fs = cv2.resize(flow, small, interpolation=cv2.INTER_AREA)
    ws = cv2.resize(wg, small, interpolation=cv2.INTER_AREA)
    fs = cv2.blur(fs, (9, 9))
    ws = cv2.blur(ws, (9, 9))
    fl = cv2.resize(fs / np.maximum(ws, 1e-3)[..., None], (W, H), interpolation=cv2.INTER_LINEAR)
    # (cv2.copyTo: a masked copy of both channels at once; np.copyto's broadcast mask took ~7 ms)
    fl = cv2.copyTo(flow, valid.view(np.uint8), fl)
    gu, gv = _pixel_grid(W, H, np.float32)
    # backward map: the source x' of frame pixel x solves x' + flow(x') = x; two fixed-point
    # steps (the flow varies fast on surfaces seen at a grazing angle)
    map_x = gu - fl[..., 0]
    map_y = gv - fl[..., 1]
    for _ in range(2):
        f2 = cv2.remap(fl, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        map_x = gu - f2[..., 0]
        map_y = gv - f2[..., 1]
    color = cv2.remap(
        background.color, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    depth = cv2.remap(
        newz.reshape(H, W),
        map_x,
        map_y,
        cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    # frame pixels no background point lands on (surfaces the background frame never saw,
    # uncovered by the motion): the background image says nothing about them
    # each point covers the 2 x 2 pixels around it: mark its top-left one on a grid padded
    # by a row and a column, then spread the marks right and down
    u0 = np.floor(u).astype(np.int32)
    v0 = np.floor(v).astype(np.int32)
    near = (u0 >= -1) & (u0 < W) & (v0 >= -1) & (v0 < H)
    corner = np.zeros((H + 1) * (W + 1), np.uint8)
    corner[((v0 + 1) * (W + 1) + u0 + 1)[near]] = 1
    corner = corner.reshape(H + 1, W + 1)
    covered = corner[1:, 1:] | corner[:-1, 1:] | corner[1:, :-1] | corner[:-1, :-1]
    covered = cv2.morphologyEx(covered, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    # where the background itself had no depth, there was no point to move: not "unseen"
    covered |= (background.depth == 0).astype(np.uint8)
    unseen = 1 - covered
    uncovered = unseen > 0
    # next to depth discontinuities the flow of the near and the far side differ and the
    # backward map mixes them: no reliable background there either
    dz = depth.copy()
    dz[dz == 0] = np.nan
    jump = np.zeros((H, W), np.uint8)
    # (where dz is nan the comparisons below are false whatever the tolerance: clipping, as
    # nan_to_num would, is all that matters, and costs a pass where nan_to_num took five)
    big = np.finfo(dz.dtype).max
    tol = _step_tolerance(np.clip(dz, -big, big))
    jx = np.abs(np.diff(dz, axis=1)) > tol[:, 1:]
    jy = np.abs(np.diff(dz, axis=0)) > tol[1:]
    jump[:, 1:] |= jx
    jump[:, :-1] |= jx
    jump[1:] |= jy
    jump[:-1] |= jy
    jump |= depth_steps(depth)
    unseen = cv2.dilate(unseen | jump, np.ones((3, 3), np.uint8)) > 0
    return color, depth, unseen, hidden_behind(depth, p[:, 2], u, v, frame.depth), uncovered


# how far (px at 640 wide) from the farther side a surface uncovered behind an occluding
# edge is filled: the strip a 4 cm motion uncovers behind a 5 cm lip seen from 0.5 m
BEHIND_EDGE_PX = 16


def fill_behind_edges(
    color: np.ndarray, depth: np.ndarray, uncovered: np.ndarray, width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pixels the motion uncovered behind an occluding edge (the floor strip behind a
    bin's lip when the bin moved), given the colour and depth of the nearest pixel on the
    strip's farther side, up to BEHIND_EDGE_PX from it, where that lies a step
    (_step_tolerance) beyond what `depth` has there (nothing, or a fill that mixed the two
    sides): what continues behind an occluder is the surface behind it. For a model of this
    view's background frame alone, which never saw the strip either: its rendering mixed
    the lip and the floor there (a band the 2D pipeline took for a change). A surface the
    motion only stretched keeps its fill (its far side is the surface itself). The farther
    side: the pixels with depth around the region within a step of the farthest of them
    nearby. Regions that touch the image border (the view moved over surfaces out of the
    frame) are left alone. Returns color, depth and (H, W) bool `filled`."""
    H, W = depth.shape
    filled = np.zeros((H, W), bool)
    if not uncovered.any():
        return color, depth, filled
    _, lab = cv2.connectedComponents(uncovered.view(np.uint8), connectivity=8)
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    inner = uncovered & ~np.isin(lab, border)
    if not inner.any():
        return color, depth, filled
    r = max(int(round(BEHIND_EDGE_PX * width / 640)), 1)
    ring = (cv2.dilate(inner.view(np.uint8), np.ones((3, 3), np.uint8)) > 0) & ~uncovered
    ring &= depth > 0
    ring_z = np.where(ring, depth, 0).astype(np.float32)
    far_z = cv2.dilate(ring_z, cv2.getStructuringElement(cv2.MORPH_RECT, (2 * r + 1,) * 2))
    far = ring & (ring_z >= far_z - _step_tolerance(far_z))
    if not far.any():
        return color, depth, filled
    dist, nearest = cv2.distanceTransformWithLabels(
        (~far).view(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    cand = inner & (dist <= r)
    # labels number the far-side pixels in raster order, from 1
    src = np.flatnonzero(far)[nearest[cand] - 1]
    z_far = depth.ravel()[src]
    z_now = depth[cand]
    beyond = (z_now <= 0) | (z_far > z_now + _step_tolerance(z_now))
    filled[cand] = beyond
    src = src[beyond]
    color, depth = color.copy(), depth.copy()
    color[filled] = color.reshape(-1, color.shape[-1])[src]
    depth[filled] = depth.ravel()[src]
    return color, depth, filled


def _step_tolerance(z: np.ndarray) -> np.ndarray:
    """Depth difference (m) between neighbouring surfaces that counts as a step: 1.5 cm + 2 %
    of the range (the sensor's noise and the re-projection's rounding stay below it)."""
    return 0.015 + 0.02 * z


def hidden_behind(
    depth: np.ndarray, z: np.ndarray, u: np.ndarray, v: np.ndarray, frame_depth: np.ndarray
) -> np.ndarray:
    """(H, W) bool: pixels where the resampled background `depth` shows a surface that a
    nearer moved point (z at u, v) covers, and the frame sees the nearer one. Where a near
    surface moved over a far one (the bin's lip over its floor), the backward map's fixed
    point finds the far side, so the re-projected image shows floor where the frame sees
    the lip: a band as wide as the two sides' flows differ, which the 2D pipeline would
    take for a change. A z-buffer of the moved points knows which side is in front; the
    frame's own depth says whether it sees that side (a thin object on the floor behind the
    lip is seen at the floor's depth and keeps its 2D evidence, and so does an object
    without a return: 3D could not stand in for 2D there)."""
    H, W = depth.shape
    iu, iv = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    inside = (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H) & (z > 1e-3)  # not behind the camera
    nearest = np.full(H * W, np.inf, np.float32)
    np.minimum.at(nearest, (iv * W + iu)[inside], z[inside].astype(np.float32, copy=False))
    # a pixel that no point lands on (the moved surface stretched) takes its neighbours'
    nearest = cv2.erode(nearest.reshape(H, W), np.ones((3, 3), np.uint8))
    hidden = (depth > 0) & (depth > nearest + _step_tolerance(depth))  # inf: no point landed
    return hidden & (frame_depth > 0) & (frame_depth < 0.5 * (depth + nearest))


def fill_from_model(
    color: np.ndarray,
    depth: np.ndarray,
    unseen: np.ndarray,
    frame: RGBDFrame,
    model: BackgroundModel,
    T_corr: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The compensated background's unseen pixels (surfaces the motion uncovered, which this
    view's background frame never saw) from the coloured model, which other views of the
    background pass may have seen: the model rendered from the frame's camera after the ICP
    correction. Returns color, depth and the pixels still unseen."""
    if model.colors is None or not unseen.any():
        return color, depth, unseen
    T_model_camera = T_corr @ model.T_workcell_world @ frame.T_world_camera
    r = render_background(model.points, model.colors, T_model_camera, frame.intrinsics, model.known)
    fill = unseen & ~r.unseen
    color, depth = color.copy(), depth.copy()
    # masked copies: a boolean gather and scatter of the colour took ~9 ms
    color = cv2.copyTo(r.color, fill.view(np.uint8), color)
    np.copyto(depth, r.depth, where=fill)
    return color, depth, unseen & ~fill


# A step of the surface (a shelf's lip above its floor) bends the inverse depth, which is
# linear in the image along any plane however steep: a second difference of 1/z above this
# (1/m; a 7.5 mm step at 0.5 m, 19 mm at 0.8 m; the sensor's noise gives ~0.01) is a step
# whose two sides move apart in the image when the background moves.
STEP_INV_DEPTH = 0.03


def depth_steps(depth: np.ndarray) -> np.ndarray:
    """(H, W) uint8: 1 where the inverse depth bends by more than STEP_INV_DEPTH between
    row or column neighbours (all three valid; the first and last row or column take the
    opposite edge's as their outer neighbour, as np.roll gave them)."""
    valid = depth > 0
    w = (1.0 / np.maximum(depth, 1e-6)).astype(np.float32, copy=False)
    w[~valid] = 0.0
    w2 = 2 * w
    out = np.zeros(depth.shape, np.uint8)
    for axis in (0, 1):
        wa, wb = _neighbours(w, axis)
        va, vb = _neighbours(valid, axis)
        bend = wa + wb
        bend -= w2
        np.abs(bend, out=bend)
        out |= valid & va & vb & (bend > STEP_INV_DEPTH)
    return out


def _neighbours(a: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """a's previous and next element along axis, wrapping around (np.roll's values): views of
    one padded copy, where two rolls made two."""
    n = a.shape[axis]
    pad = np.concatenate([a.take([n - 1], axis), a, a.take([0], axis)], axis)
    before = [slice(None)] * a.ndim
    after = [slice(None)] * a.ndim
    before[axis], after[axis] = slice(0, n), slice(2, n + 2)
    return pad[tuple(before)], pad[tuple(after)]


@functools.lru_cache(maxsize=4)
def _pixel_grid(W: int, H: int, dtype: type) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) column and row coordinates of every pixel (read-only, kept per image size)."""
    gu, gv = np.meshgrid(np.arange(W, dtype=dtype), np.arange(H, dtype=dtype))
    gu.flags.writeable = False
    gv.flags.writeable = False
    return gu, gv
