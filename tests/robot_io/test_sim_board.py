"""The simulator's ChArUco board (robot_io/sim/board.py): composited with the right depth
and occlusion, placed in (and moving with) the workcell, and the calibration truth options
of the simulated camera (true mount, true workcell pose)."""

from __future__ import annotations

import numpy as np
import pytest

from robot_io.errors import RobotIOError
from robot_io.poses import invert, look_at, make_pose
from robot_io.sim.arm import SimArm
from robot_io.sim.camera import SimCamera

BOARD = {"squares_x": 9, "squares_y": 6, "square_m": 0.028, "marker_m": 0.021,
         "dictionary": "DICT_4X4_50", "legacy": False}  # fmt: skip
EYE, TARGET = [0.05, 0.48, 0.2], [0.0, 0.5, -0.25]


def frame(board=BOARD, objects=(), pose=None, **options):
    cam = SimCamera(workcell="tote", board=board, noise=False, **options)
    with cam:
        cam.set_pose(look_at(EYE, TARGET, [0, 1, 0]) if pose is None else pose)
        if objects:
            cam.world.begin_pass("round", 0)
            cam.world.place(list(objects), np.random.default_rng(3))
        return cam.read(), cam


def plane_depth(cam: SimCamera, T_world_camera) -> np.ndarray:
    """(H, W) exact z-depth of the board plane, inf outside the board."""
    K = cam.intrinsics
    T_cb = invert(T_world_camera) @ cam.world.T_world_workcell @ cam.board.T_workcell_board
    n, o = T_cb[:3, 2], T_cb[:3, 3]
    rays = K.rays()
    t = (n @ o) / (rays @ n)
    p = rays * t[..., None]
    b = (p - o) @ T_cb[:3, :3]
    w, h = cam.board.size_m
    inside = (b[..., 0] >= 0) & (b[..., 0] <= w) & (b[..., 1] >= 0) & (b[..., 1] <= h)
    return np.where(inside, t, np.inf)


def test_board_depth_is_its_plane_and_it_is_background():
    f, cam = frame()
    plain, _ = frame(board=None)
    z = plane_depth(cam, cam.current_pose())
    on = np.isfinite(z)
    inner = on & np.roll(on, 2, 0) & np.roll(on, -2, 0) & np.roll(on, 2, 1) & np.roll(on, -2, 1)
    assert inner.sum() > 10000
    np.testing.assert_allclose(f.depth[inner], z[inner], atol=1e-5)
    assert np.all(f.depth[inner] < plain.depth[inner])  # on top of the floor (3 mm plate)
    assert np.all(f.ground_truth["mask"] == 0)
    # the print: dark squares and white paper, the rest of the image untouched
    assert f.color[inner].min() < 40 and f.color[inner].max() > 150
    far = ~np.isfinite(plane_depth(cam, cam.current_pose()))
    far &= np.roll(far, 3, 0) & np.roll(far, -3, 0) & np.roll(far, 3, 1) & np.roll(far, -3, 1)
    np.testing.assert_array_equal(f.color[far], plain.color[far])


def test_an_object_on_the_board_hides_it():
    f, cam = frame(objects=["soda_can"])
    obj = f.ground_truth["mask"] == 1
    assert obj.sum() > 500
    z = plane_depth(cam, cam.current_pose())
    over = obj & np.isfinite(z)
    assert over.sum() > 200  # the can stands on the board
    assert np.all(f.depth[over] < z[over] - 1e-3)


def test_board_moves_with_the_workcell_and_the_camera_uses_its_true_mount():
    T_wc = make_pose(t=[0.02, 0.51, -0.25])
    f, cam = frame(workcell_pose=T_wc.tolist())
    np.testing.assert_allclose(cam.world.T_world_workcell, T_wc)
    T_wb = cam.world.T_world_workcell @ cam.board.T_workcell_board
    np.testing.assert_allclose(T_wb[:3, 3], T_wc[:3, 3] + [-0.126, 0.084, 0.003], atol=1e-9)
    mount = make_pose(t=[0.01, 0.0, 0.06])
    cam = SimCamera(workcell="tote", board=BOARD, mount=mount.tolist())
    arm = SimArm()
    with cam, arm:
        cam.follow(arm, make_pose(t=[0.0, 0.0, 0.06]))  # the collector's belief
        np.testing.assert_allclose(cam.current_pose(), arm.true_tool_pose() @ mount)


def test_a_board_out_of_view_changes_nothing():
    away = look_at([0.0, 0.2, 0.3], [0.0, -0.5, 0.3], [0, 0, 1])  # looking away from the tote
    f, _ = frame(pose=away)
    g, _ = frame(board=None, pose=away)
    np.testing.assert_array_equal(f.color, g.color)
    np.testing.assert_array_equal(f.depth, g.depth)


def test_bad_board_options():
    with pytest.raises(RobotIOError, match="expected a board.json with"):
        SimCamera(workcell="tote", board={"squares_x": 9})
    with pytest.raises(RobotIOError, match="unknown dictionary"):
        SimCamera(workcell="tote", board={**BOARD, "dictionary": "DICT_NOPE"})
    with pytest.raises(RobotIOError, match=r"expected a \(4, 4\) board_pose"):
        SimCamera(workcell="tote", board=BOARD, board_pose=[1, 2, 3])
