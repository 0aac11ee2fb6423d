"""The simulator's real-sensor effects: each does what its docstring says, and nothing when off.

IR projector shadows, the band a stereo camera's second imager does not see, a range scale
that drifts between the passes, correlated stereo noise and planar bias, auto-exposure and
white balance drift, a local shadow, changes outside the workcell, the workcell displaced by
a range, lens distortion, and a capture while the arm settles.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from robot_io.errors import RobotIOError
from robot_io.poses import invert, look_at, make_pose, rotation_angle, translation_distance
from robot_io.sim import exposure
from robot_io.sim.arm import SimArm
from robot_io.sim.bench import bench_viewpoints
from robot_io.sim.camera import SimCamera
from robot_io.sim.projector import projector_shadow
from robot_io.sim.world import SimWorld, _camera_dirs
from robot_io.types import Intrinsics, WorkcellSpec

SCENES = {
    "shelf_bin": ["tea_box", "chips_tube", "soda_can"],
    "tote": ["cracker_box", "chips_tube", "soda_can", "tea_box"],
}


def _camera(workcell: str = "shelf_bin", view: int = 7, **options) -> SimCamera:
    cam = SimCamera(workcell=workcell, seed=1, **options)
    cam.connect()
    cam.set_pose(bench_viewpoints(cam, 18)[view])
    return cam


def _runs(mask_row: np.ndarray):
    """(start, end) of every run of True in a 1D bool array."""
    d = np.diff(np.concatenate([[0], mask_row.astype(np.int8), [0]]))
    return zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True)


# ---------------------------------------------------------------- IR projector shadows


@pytest.mark.parametrize("workcell", ["shelf_bin", "tote"])
@pytest.mark.parametrize("offset", [0.04, -0.04])
def test_projector_shadows_are_one_sided_bands_beside_nearer_surfaces(workcell, offset):
    cam = _camera(workcell, noise=False, projector_offset_m=offset)
    cam.world.place(SCENES[workcell], rng=np.random.default_rng(2))
    frame = cam.read()
    z = frame.ground_truth["depth"]
    shadow = (frame.depth == 0) & (z > 0)  # noise off: the projector is the only hole source
    assert 0.002 < shadow.mean() < 0.05
    toward = 1 if offset > 0 else -1  # the projector's side along image x
    fx, W = cam.intrinsics.fx, z.shape[1]
    total, beside, opposite, widths = 0, 0, 0, []
    for v in range(0, z.shape[0], 2):
        for s, e in _runs(shadow[v]):
            if s == 0 or e == W:
                continue
            total += 1
            near, other = (z[v, e], z[v, s - 1]) if toward > 0 else (z[v, s - 1], z[v, e])
            beside += bool(0 < near < z[v, s:e].min() - 0.005)
            opposite += bool(0 < other < z[v, s:e].min() - 0.005 <= near)
            # the band's width is f b (1/z_near - 1/z_far) next to the occluding edge
            far = z[v, s:e].mean()
            if e - s > 2 and 0 < near < far - 0.03:
                widths.append((e - s) / (fx * abs(offset) * (1 / near - 1 / far)))
    # next to each shadow, on the projector's side, a nearer surface casts it (the rest:
    # attached shadows on curved objects); one nearer on the other side alone never does
    assert total > 50
    assert beside >= 0.85 * total, (beside, total)
    assert opposite <= 0.02 * total, (opposite, total)
    assert 0.8 < np.median(widths) < 1.2, np.median(widths)


def test_projector_shadow_matches_casting_every_pixel():
    """The row-scan candidates miss nothing: the same mask as a visibility ray from every
    pixel with depth, and no shadow at all without an offset."""
    cam = _camera("tote", view=3, noise=False)
    cam.world.place(SCENES["tote"], rng=np.random.default_rng(5))
    T, K = cam.current_pose(), cam.intrinsics
    r = cam.world.render_full(T, K)
    assert not projector_shadow(cam.world, T, K, r, 0.0).any()
    fast = projector_shadow(cam.world, T, K, r, 0.05)
    rays = _camera_dirs(K).reshape(-1, 3).astype(np.float64)
    idx = np.flatnonzero(r.depth.ravel() > 0)
    P = rays[idx] * r.depth.ravel()[idx, None]
    proj = np.array([0.05, 0.0, 0.0])
    start = P + 1e-4 * (proj - P) / np.linalg.norm(proj - P, axis=1, keepdims=True)
    blocked = cam.world.segments_blocked(T, start, np.broadcast_to(proj, P.shape))
    ref = np.zeros(r.depth.size, bool)
    ref[idx[blocked]] = True
    ref[r.behind_idx] = False
    assert ref.sum() > 1000
    assert not (fast.ravel() & ~ref).any()  # nothing shadowed that the projector sees
    assert (ref & ~fast.ravel()).sum() <= 0.002 * ref.sum()  # at most a stray pixel missed


@pytest.mark.parametrize("offset", [0.05, -0.05])
def test_stereo_band_is_what_the_second_imager_cannot_see(offset):
    """No depth along the image side away from the second imager, f b / z px wide on each
    row: each pixel's point projected into an imager offset by b sees it outside its image,
    the last pixel inside it sees it in. Nothing else changes, and nothing without it."""
    plain = _camera("tote", view=3, noise=False)
    cam = _camera("tote", view=3, noise=False, stereo_band_m=offset)
    for c in (plain, cam):
        c.world.place(SCENES["tote"], rng=np.random.default_rng(5))
    ref, frame = plain.read(), cam.read()
    z = frame.ground_truth["depth"]
    band = (frame.depth == 0) & (ref.depth > 0)
    assert np.array_equal(frame.depth[~band], ref.depth[~band])
    assert np.array_equal(frame.color, ref.color)
    K, W = cam.intrinsics, z.shape[1]
    u = np.arange(W, dtype=np.float64)[None, :]
    with np.errstate(divide="ignore"):
        u2 = u - K.fx * offset / np.where(z > 0, z, np.inf)  # the column in the other imager
    assert np.array_equal(band, (z > 0) & ((u2 < -0.5) | (u2 > W - 0.5)))
    side = band[:, : W // 2] if offset > 0 else band[:, W // 2 :]
    assert band.sum() == side.sum() > 0.05 * z.size  # one side only: 61 px at 0.5 m
    widths = []
    for v in range(0, z.shape[0], 8):  # each row's band starts at the edge, f b / z wide
        runs = list(_runs(band[v] if offset > 0 else band[v, ::-1]))
        if runs:
            s, e = runs[0]
            assert s == 0
            widths.append(e / (K.fx * abs(offset) / z[v, e - 1 if offset > 0 else W - e]))
    assert len(widths) > 20 and 0.95 < np.median(widths) < 1.05, widths


def test_range_drift_scales_each_rounds_depth_and_not_the_background_pass():
    """The object rounds read every depth a share of its range farther or nearer, drawn per
    round within the magnitudes (either sign), the background pass as it is."""
    plain = _camera("tote", view=3, noise=False)
    cam = _camera("tote", view=3, noise=False, range_drift=(0.005, 0.015))
    assert np.array_equal(cam.read().depth, plain.read().depth)  # the background pass
    drifts = []
    for index in range(6):
        for c in (plain, cam):
            c.world.begin_pass("round", index)
        ref, frame = plain.read(), cam.read()
        valid = ref.depth > 0
        assert np.array_equal(frame.depth > 0, valid)
        ratio = frame.depth[valid] / ref.depth[valid]
        assert np.ptp(ratio) < 1e-5  # one share of the range over the whole image
        drifts.append(float(ratio.mean()) - 1.0)
        assert 0.005 - 1e-5 <= abs(drifts[-1]) <= 0.015 + 1e-5
        assert abs(drifts[-1] - cam.range_drift()) < 1e-5
    assert min(drifts) < 0 < max(drifts) and len(set(np.round(drifts, 6))) == 6


# ---------------------------------------------------------------- stereo noise and bias


def _depth_error(cam: SimCamera, frames: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for _ in range(frames):
        f = cam.read()
        z = f.ground_truth["depth"]
        ok = (f.depth > 0) & (z > 0)
        e = np.where(ok, (f.depth - z) / (z / 0.5) ** 2, 0.0)  # error scaled to 0.5 m
        out.append((e, ok))
    return out


def _autocorrelation(e: np.ndarray, ok: np.ndarray, lag: int) -> float:
    a, b = e[:, :-lag], e[:, lag:]
    m = ok[:, :-lag] & ok[:, lag:]
    return float(np.mean(a[m] * b[m]) / np.mean(e[ok] ** 2))


def test_correlated_depth_noise_is_smooth_new_every_frame_and_sized_as_configured():
    quiet = dict(depth_sigma_m=1e-6, dropout=0.0, edge_hole_prob=0.0)
    smooth = _camera("shelf_bin", depth_correlated_sigma_m=0.0008, **quiet)
    (e1, ok1), (e2, ok2) = _depth_error(smooth, 2)
    assert _autocorrelation(e1, ok1, 16) > 0.6
    assert 0.2 < _autocorrelation(e1, ok1, 32) < 0.7  # correlation length ~40 px
    assert np.std(e1[ok1]) == pytest.approx(0.0008, rel=0.35)
    both = ok1 & ok2
    assert abs(np.corrcoef(e1[both], e2[both])[0, 1]) < 0.3  # a fresh field every frame
    # today's iid noise alone has no spatial correlation
    ((e0, ok0),) = _depth_error(_camera("shelf_bin"))
    assert abs(_autocorrelation(e0, ok0, 16)) < 0.05


def test_planar_bias_is_a_per_frame_offset_and_tilt():
    quiet = dict(depth_sigma_m=1e-6, dropout=0.0, edge_hole_prob=0.0)
    cam = _camera("shelf_bin", depth_bias_m=0.001, **quiet)
    xy = cam.intrinsics.normalized()
    coefs = []
    for e, ok in _depth_error(cam, 12):
        A = np.column_stack([np.ones(ok.sum()), xy[ok][:, 0], xy[ok][:, 1]])
        c, res, *_ = np.linalg.lstsq(A, e[ok], rcond=None)
        assert np.sqrt(res[0] / ok.sum()) < 2e-5  # exactly a plane in image coordinates
        coefs.append(c)
    coefs = np.array(coefs)
    assert 0.0004 < np.std(coefs[:, 0]) < 0.002  # offset: sigma 1 mm at 0.5 m
    # tilt: ~ +-1 mm more at the image's side edges (x = +-0.52), as much top to bottom
    assert 0.0004 < np.std(coefs[:, 1] * 0.5) < 0.002
    assert 0.0004 < np.std(coefs[:, 2] * 0.5) < 0.002


# ---------------------------------------------------------------- exposure drift


def test_exposure_response_is_not_a_linear_gain():
    table = exposure.lut(1.25, (1.0, 1.0, 1.0))[:, 0, 0].astype(float)
    x = np.arange(256.0)
    ratio = table[1:] / x[1:]
    assert ratio[40 - 1] > ratio[200 - 1] + 0.025  # mid-tones scale more than highlights
    assert table[250] == 255 and table[0] == 0
    np.testing.assert_array_equal(exposure.lut(1.0, (1.0, 1.0, 1.0))[:, 0, 1], np.arange(256))
    E = np.linspace(0, 1, 50)
    np.testing.assert_allclose(exposure.inverse_response(exposure.response(E)), E, atol=1e-9)


def test_exposure_and_white_balance_drift_between_passes_and_slightly_between_frames():
    cam = _camera("shelf_bin", noise=False, exposure_drift=1.0)
    off = _camera("shelf_bin", noise=False)
    cam.world.begin_pass("background")
    bg = [cam.read().color.astype(float) for _ in range(2)]
    means = {}
    for i in range(4):
        cam.world.begin_pass("round", index=i)
        means[i] = cam.read().color.reshape(-1, 3).astype(float).mean(axis=0)
    m_bg = bg[0].reshape(-1, 3).mean(axis=0)
    gains = np.array([means[i] / m_bg for i in means])  # per round, per channel
    assert np.abs(gains.mean(axis=1) - 1).max() > 0.04  # exposure changed
    assert np.abs(gains[:, 0] - gains[:, 2]).max() > 0.03  # white balance changed
    assert len({tuple(np.round(g, 3)) for g in gains}) == 4  # every pass its own
    # within a pass, frames differ by the loops' jitter only
    jitter = np.abs(bg[0] - bg[1]).mean()
    assert 0 < jitter < 4
    # the same pass again: the same setting (resumable), up to the jitter
    cam.world.begin_pass("round", index=2)
    np.testing.assert_allclose(cam.read().color.reshape(-1, 3).mean(axis=0), means[2], rtol=0.04)
    # off: a round looks exactly like the background
    off.world.begin_pass("round", index=0)
    a = off.read().color
    off.world.begin_pass("background")
    np.testing.assert_array_equal(a, off.read().color)


# ---------------------------------------------------------------- local shadow


@pytest.mark.parametrize("workcell", ["shelf_bin", "tote"])
def test_local_shadow_darkens_part_of_the_workcell_softly_and_differently_per_round(workcell):
    cam = _camera(workcell, noise=False, local_shadow=1.0)
    ref = _camera(workcell, noise=False)
    darkened = []
    for i in range(4):
        for c in (cam, ref):
            c.world.begin_pass("round", index=i)
        a, b = cam.read(), ref.read()
        np.testing.assert_array_equal(a.depth, b.depth)  # light only, geometry unchanged
        np.testing.assert_array_equal(a.ground_truth["mask"], b.ground_truth["mask"])
        lit = b.color.astype(float).mean(axis=2)
        ratio = a.color.astype(float).mean(axis=2) / np.maximum(lit, 1.0)
        ok = lit > 30
        dark = ok & (ratio < 0.97)
        assert 0.03 < dark.mean() < 0.85, dark.mean()
        assert ratio[ok].min() < 0.85  # a real shadow: >= 15 % darker somewhere
        assert np.all(ratio[ok] < 1.02)  # never brighter
        # soft: a penumbra, pixels darkened by a share of the full shadow, not a hard edge
        d = np.where(ok, 1.0 - ratio, 0.0)
        full = np.percentile(d[dark], 99)
        assert ((d > 0.25 * full) & (d < 0.75 * full)).sum() > 0.1 * dark.sum()
        darkened.append(dark)
    assert np.mean(darkened[0] != darkened[1]) > 0.02
    cam.world.begin_pass("background")
    ref.world.begin_pass("background")
    np.testing.assert_array_equal(cam.read().color, ref.read().color)


def test_a_round_with_the_new_conditions_restores_exactly():
    opts = dict(
        noise=False, local_shadow=1.0, outside_changes=True, background_shift_m=(0.01, 0.03)
    )
    a = _camera("tote", view=0, **opts)
    a.world.begin_pass("round", index=3)
    records = json.loads(json.dumps(a.world.place(["cloth"], rng=np.random.default_rng(2))))
    fa = a.world.render(a.current_pose(), a.intrinsics)
    b = _camera("tote", view=0, **opts)
    b.world.begin_pass("round", index=1)
    b.world.restore(records)
    fb = b.world.render(a.current_pose(), b.intrinsics)
    for x, y in zip(fa, fb, strict=True):
        np.testing.assert_array_equal(x, y)


# ---------------------------------------------------------------- outside the workcell


def _interior_hull(world: SimWorld, T_world_camera: np.ndarray, K: Intrinsics) -> ConvexHull:
    (x0, y0, z0), (x1, y1, z1) = world.model.interior
    corners = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)])
    T = invert(T_world_camera) @ world.T_world_workcell
    return ConvexHull(K.project(corners @ T[:3, :3].T + T[:3, 3]))


def _inside(hull: ConvexHull, uv: np.ndarray, margin: float = 0.5) -> np.ndarray:
    return np.all(uv @ hull.equations[:, :2].T + hull.equations[:, 2] < -margin, axis=1)


def _wide_views(cam: SimCamera) -> list[np.ndarray]:
    """Views from further out than the grid (a tote seen from 0.55 m above its rim, as the
    ARC 2017 pair was; a shelf bin from 0.6 m), still inside the opening's prism."""
    spec = cam.world.workcell
    Twc = spec.T_world_workcell
    w, d, h = spec.size
    out = []
    for a, b in [(-0.12, 0.0), (0.12, 0.0), (0.0, 0.06), (0.0, -0.06)]:
        if spec.kind == "tote":
            eye, aim, up = [a, b, h + 0.55], [a / 3, b / 3, 0.0], [0, 1, 0]
        else:
            eye, aim, up = [a, -d / 2 - 0.6, h / 2 + b], [a / 3, 0.0, h / 2 + b / 3], [0, 0, 1]
        R, t = Twc[:3, :3], Twc[:3, 3]
        out.append(look_at(R @ eye + t, R @ aim + t, R @ np.asarray(up, float)))
    return out


@pytest.mark.parametrize("workcell", ["shelf_bin", "tote"])
def test_outside_changes_stay_outside_the_projected_interior(workcell):
    cam = _camera(workcell, noise=False, outside_changes=True)
    ref = _camera(workcell, noise=False)
    K = cam.intrinsics
    lo, hi = cam.world.model.interior
    seen, between_passes, first_view = 0, 0, None
    for p, index in enumerate([None, 0, 1, 2, 3]):
        kind = "background" if index is None else "round"
        for c in (cam, ref):
            c.world.begin_pass(kind, index)
        for m in cam.world._outside:  # never inside the interior box
            v = m.vertices
            assert not np.any(np.all((v > lo + 1e-6) & (v < hi - 1e-6), axis=1))
        prev = None
        for view, T in enumerate(bench_viewpoints(cam, 18) + _wide_views(cam)):
            cam.set_pose(T)
            ref.set_pose(T)
            a, b = cam.read(), ref.read()
            np.testing.assert_array_equal(a.ground_truth["mask"], b.ground_truth["mask"])
            changed = (np.abs(a.depth - b.depth) > 1e-4) | (a.color != b.color).any(axis=2)
            v, u = np.nonzero(changed)
            seen += len(u)
            hull = _interior_hull(cam.world, T, K)
            inside = _inside(hull, np.column_stack([u, v]).astype(float))
            assert not inside.any(), f"{workcell} view {view}: {inside.sum()} px inside"
            if view == 0:
                prev = a.depth
        if p > 0:
            between_passes += int((np.abs(prev - first_view) > 1e-4).sum())
        first_view = prev
    assert seen > 20000  # the things are in view
    assert between_passes > 0  # and they change between passes


# ---------------------------------------------------------------- workcell displaced


def test_workcell_displacement_drawn_per_round_from_ranges():
    world = SimWorld(
        WorkcellSpec.shelf_bin(), seed=4, background_shift_m=(0.01, 0.03),
        background_shift_deg=(1.0, 3.0),
    )  # fmt: skip
    nominal = world.workcell.T_world_workcell
    shifts, angles = [], []
    for i in range(12):
        world.begin_pass("round", index=i)
        moved = world.T_world_workcell
        # the floor center moves by the translation plus the rotation about it (tiny)
        shifts.append(translation_distance(moved, nominal))
        angles.append(np.rad2deg(rotation_angle(moved, nominal)))
    assert min(shifts) >= 0.0099 and max(shifts) <= 0.0301
    assert min(angles) >= 0.999 and max(angles) <= 3.001
    assert np.ptp(shifts) > 0.008 and np.ptp(angles) > 0.8
    with pytest.raises(RobotIOError, match="range"):
        SimWorld(WorkcellSpec.tote(), background_shift_m=(0.03, 0.01))


# ---------------------------------------------------------------- lens distortion


def test_distorted_render_is_the_pinhole_render_seen_through_the_lens():
    """Ground truth of a distorted camera: pixel (u, v) shows what the pinhole camera shows
    at K (undistort(u, v)): mask and depth agree off the silhouettes."""
    dist = (-0.0565, 0.0682, 0.00037, 0.00069, -0.0218)
    pin = _camera("shelf_bin", view=4, noise=False)
    bent = _camera("shelf_bin", view=4, noise=False, dist=dist)
    for c in (pin, bent):
        c.world.place(SCENES["shelf_bin"], rng=np.random.default_rng(3))
    a, b = pin.read(), bent.read()
    K = bent.intrinsics
    xy = K.normalized().astype(np.float32)
    mx, my = xy[..., 0] * K.fx + K.cx, xy[..., 1] * K.fy + K.cy
    inside = (mx > 0) & (mx < K.width - 1) & (my > 0) & (my < K.height - 1)
    mask = cv2.remap(a.ground_truth["mask"], mx, my, cv2.INTER_NEAREST)
    depth = cv2.remap(a.ground_truth["depth"], mx, my, cv2.INTER_LINEAR)
    agree = mask == b.ground_truth["mask"]
    assert agree[inside].mean() > 0.997
    assert (b.ground_truth["mask"] > 0).sum() > 10000
    smooth = (
        inside & agree & (cv2.morphologyEx(b.depth, cv2.MORPH_GRADIENT, np.ones((3, 3))) < 0.005)
    )
    assert np.percentile(np.abs(depth - b.depth)[smooth], 99) < 5e-4
    # and the lens really bends: without the remap they disagree much more
    assert (a.ground_truth["mask"] != b.ground_truth["mask"])[inside].mean() > 3 * (
        1 - agree[inside].mean()
    )


# ---------------------------------------------------------------- arm settling


def test_settling_arm_captures_off_the_reported_pose_by_its_oscillation():
    arm = SimArm(settle_m=0.001, repeatability_m=0.0)
    arm.connect()
    cam = SimCamera(workcell="shelf_bin", seed=1)
    T_tool_camera = make_pose(t=[0.0, 0.0, 0.05])
    offsets, moved = [], []
    for T in bench_viewpoints(cam, 15):
        arm.move_to(T @ invert(T_tool_camera))
        offsets.append(translation_distance(arm.true_tool_pose(), arm.tool_pose()))
        moved.append(translation_distance(arm.true_tool_pose(-0.01), arm.true_tool_pose(0.01)))
    assert max(offsets) <= 0.001 + 1e-12
    assert 0.35e-3 < np.mean(offsets) < 0.9e-3  # 0.64 mm on average
    assert 0.2e-3 < np.mean(moved) < 1.2e-3  # ~1 mm during a 20 ms exposure at the peak
    still = SimArm()
    assert not still.settling
    np.testing.assert_array_equal(still.true_tool_pose(0.01), still.true_tool_pose())
    with pytest.raises(RobotIOError, match="settle_m"):
        SimArm(settle_m=-0.001)
    with pytest.raises(RobotIOError, match="exposure_s"):
        SimCamera(exposure_s=0.0)


def test_settling_blurs_color_along_the_image_motion_and_mixes_depth_at_edges():
    arm = SimArm(settle_m=0.002, repeatability_m=0.0, seed=3)
    arm.connect()
    cam = SimCamera(workcell="shelf_bin", seed=1, noise=False)
    cam.connect()
    cam.world.place(SCENES["shelf_bin"], rng=np.random.default_rng(2))
    T_tool_camera = make_pose(t=[0.0, 0.0, 0.05])
    cam.follow(arm, T_tool_camera)
    K = cam.intrinsics
    checked = 0
    for T in bench_viewpoints(cam, 15)[::3]:
        arm.move_to(T @ invert(T_tool_camera))
        frame = cam.read()
        mid = cam.current_pose()
        sharp = cam.world.render_full(mid, K)
        # ground truth: the mask at the mid-exposure pose
        np.testing.assert_array_equal(frame.ground_truth["mask"], sharp.instance)
        # image motion of the view's center point between the exposure's start and end
        e = cam.config.exposure_s
        P = np.array([0.0, 0.0, float(sharp.depth[240, 320])])
        ends = [invert(arm.true_tool_pose(dt) @ T_tool_camera) @ mid for dt in (-e / 2, e / 2)]
        uv = [K.project((E[:3, :3] @ P + E[:3, 3])[None])[0] for E in ends]
        flow = uv[1] - uv[0]
        if np.linalg.norm(flow) < 1.5:
            continue
        checked += 1
        d = flow / np.linalg.norm(flow)
        gray = [
            cv2.cvtColor(c, cv2.COLOR_RGB2GRAY).astype(np.float32)
            for c in (sharp.color, frame.color)
        ]
        energy = []
        for g in gray:
            gx = cv2.Sobel(g, cv2.CV_32F, 1, 0)
            gy = cv2.Sobel(g, cv2.CV_32F, 0, 1)
            along = np.mean((gx * d[0] + gy * d[1]) ** 2)
            across = np.mean((-gx * d[1] + gy * d[0]) ** 2)
            energy.append((along, across))
        (a0, c0), (a1, c1) = energy
        assert a1 / a0 < c1 / c0 - 0.05, (a1 / a0, c1 / c0)  # smeared along the motion
        # depth: changed (mixed or dropped) only near depth edges
        changed = np.abs(frame.depth - sharp.depth) > 1e-3
        edge = cv2.morphologyEx(sharp.depth, cv2.MORPH_GRADIENT, np.ones((3, 3))) > 0.01
        reach = int(np.ceil(np.linalg.norm(flow))) + 2
        near_edge = cv2.dilate(edge.astype(np.uint8), np.ones((2 * reach + 1,) * 2)) > 0
        assert changed.sum() > 50
        assert np.mean(near_edge[changed]) > 0.97
        assert (frame.depth[changed] == 0).mean() > 0.2  # holes
        assert (frame.depth[changed] > 0).mean() > 0.2  # and mixed ("flying") pixels
    assert checked >= 2
