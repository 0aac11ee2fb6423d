"""Viewpoint grids (geometry, reach with margin, subsets, check_grid, round trip) and hand-eye."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from calibration.grids import ViewpointGrid, check_grid, make_grid
from calibration.hand_eye import calibrate_hand_eye, default_T_tool_camera, hand_eye_residuals
from robot_io.poses import invert, make_pose, rotation_angle
from robot_io.sim.arm import SimArm
from robot_io.sim.kinematics import UR5eKinematics
from robot_io.types import Intrinsics, WorkcellSpec

K = Intrinsics.f200_like()
T_TOOL_CAMERA = default_T_tool_camera()
MIN_RANGE, MAX_RANGE = 0.2, 1.2


def _to_workcell(wc: WorkcellSpec, T_world_camera: np.ndarray) -> np.ndarray:
    return invert(wc.T_world_workcell) @ T_world_camera


def _project(T_world_camera: np.ndarray, pts_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels and (N,) depths of world points."""
    Tcw = invert(T_world_camera)
    pc = pts_world @ Tcw[:3, :3].T + Tcw[:3, 3]
    uv = np.column_stack([K.fx * pc[:, 0] / pc[:, 2] + K.cx, K.fy * pc[:, 1] / pc[:, 2] + K.cy])
    return uv, pc[:, 2]


def _in_image(uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    return (
        (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
    )


def _world(wc: WorkcellSpec, pts_wc: np.ndarray) -> np.ndarray:
    T = wc.T_world_workcell
    return np.asarray(pts_wc) @ T[:3, :3].T + T[:3, 3]


@pytest.mark.parametrize(("kind", "rows", "cols"), [("shelf_bin", 3, 5), ("tote", 3, 6)])
def test_full_grid_layout(kind, rows, cols):
    grid = make_grid(WorkcellSpec.default(kind))
    assert (grid.rows, grid.cols, grid.workcell_kind, grid.name) == (rows, cols, kind, "full")
    assert grid.ids == list(range(rows * cols))
    for vp in grid:
        assert vp.id == vp.row * cols + vp.col  # row-major
        R = vp.T_world_camera[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    eyes = np.array([vp.T_world_camera[:3, 3] for vp in grid])
    d = np.linalg.norm(eyes[:, None] - eyes[None], axis=-1)
    assert d[~np.eye(len(eyes), dtype=bool)].min() > 0.03  # distinct stations


def test_shelf_grid_looks_into_the_bin():
    wc = WorkcellSpec.shelf_bin()
    w, dep, h = wc.size
    grid = make_grid(wc)
    aims = []
    for vp in grid:
        T = _to_workcell(wc, vp.T_world_camera)
        eye, z, x = T[:3, 3], T[:3, 2], T[:3, 0]
        standoff = -dep / 2 - eye[1]
        assert 0.30 <= standoff <= 0.45, (vp.id, standoff)
        assert z[1] > 0.9  # looking into the bin (away from the robot)
        assert x[0] > 0.9  # image x along workcell +x, image upright
        # the optical axis enters through the opening and ends on the back wall inside the bin
        at_opening = eye + z * ((-dep / 2 - eye[1]) / z[1])
        assert abs(at_opening[0]) < w / 2 and 0 < at_opening[2] < h, vp.id
        at_back = eye + z * ((dep / 2 - eye[1]) / z[1])
        assert abs(at_back[0]) < w / 2 and 0 < at_back[2] < h, vp.id
        aims.append(eye + z * (-eye[1] / z[1]))  # where the axis crosses mid-depth
        # the whole back wall is within the sensor's range
        back = np.array([[sx * w / 2, dep / 2, sz] for sx in (-1, 0, 1) for sz in (0, h / 2, h)])
        _, depth = _project(vp.T_world_camera, _world(wc, back))
        assert np.all((depth > MIN_RANGE) & (depth < MAX_RANGE)), (vp.id, depth)
        # and the near edge of the opening is beyond the minimum range
        front = np.array([[sx * w / 2, -dep / 2, sz] for sx in (-1, 1) for sz in (0, h)])
        _, depth = _project(vp.T_world_camera, _world(wc, front))
        assert np.all(depth > MIN_RANGE)
    # not all at one point: the optical axes cross mid-depth spread over the interior
    aims = np.array(aims)
    assert np.ptp(aims[:, 0]) > 0.1 and np.ptp(aims[:, 2]) > 0.05


def test_center_view_sees_the_opening():
    wc = WorkcellSpec.shelf_bin()
    w, dep, h = wc.size
    center = make_grid(wc, "center").viewpoints[0]
    assert center.id == 7
    xs, zs = np.meshgrid(np.linspace(-w / 2, w / 2, 28), np.linspace(0, h, 23))
    opening = np.column_stack([xs.ravel(), np.full(xs.size, -dep / 2), zs.ravel()])
    uv, depth = _project(center.T_world_camera, _world(wc, opening))
    assert _in_image(uv, depth).mean() >= 0.95
    # most of the bin floor is visible too
    xs, ys = np.meshgrid(np.linspace(-w / 2, w / 2, 20), np.linspace(-dep / 2, dep / 2, 20))
    floor = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    uv, depth = _project(center.T_world_camera, _world(wc, floor))
    assert _in_image(uv, depth).mean() >= 0.8


def test_tote_grid_looks_down_into_the_tote():
    wc = WorkcellSpec.tote()
    w, dep, h = wc.size
    grid = make_grid(wc)
    hits = []
    for vp in grid:
        T = _to_workcell(wc, vp.T_world_camera)
        eye, z, x = T[:3, 3], T[:3, 2], T[:3, 0]
        assert eye[2] > h + 0.25  # above the rim
        assert z[2] < -0.9  # looking down
        assert x[0] > 0.9  # image x along +x
        hit = eye + z * (-eye[2] / z[2])  # optical axis on the floor
        assert abs(hit[0]) < w / 2 and abs(hit[1]) < dep / 2
        hits.append(hit)
        floor = np.array(
            [[sx * w / 2, sy * dep / 2, 0.0] for sx in (-1, 0, 1) for sy in (-1, 0, 1)]
        )
        _, depth = _project(vp.T_world_camera, _world(wc, floor))
        assert np.all((depth > MIN_RANGE) & (depth < MAX_RANGE))
    hits = np.array(hits)
    assert np.ptp(hits[:, 0]) > 0.1 and np.ptp(hits[:, 1]) > 0.05
    # the center-ish views see most of the tote floor
    xs, ys = np.meshgrid(np.linspace(-w / 2, w / 2, 30), np.linspace(-dep / 2, dep / 2, 20))
    floor = _world(wc, np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)]))
    uv, depth = _project(grid.by_id(8).T_world_camera, floor)
    assert _in_image(uv, depth).mean() >= 0.7


@pytest.mark.parametrize("kind", ["shelf_bin", "tote"])
def test_default_grids_reachable_with_margin(kind):
    grid = make_grid(WorkcellSpec.default(kind))
    arm = SimArm()
    check_grid(grid, arm, T_TOOL_CAMERA)  # raises on any failure
    kin = UR5eKinematics()
    box = arm.workspace
    margin = 0.05
    for vp in grid:
        T = vp.T_world_tool(T_TOOL_CAMERA)
        p = T[:3, 3]
        assert np.all(p >= np.array(box.min_xyz) + margin) and np.all(
            p <= np.array(box.max_xyz) - margin
        ), (vp.id, p)
        # camera and flange well outside the robot base (a ~0.15 m cylinder around z)
        assert math.hypot(*p[:2]) > 0.2 and math.hypot(*vp.T_world_camera[:2, 3]) > 0.2
        # still reachable when the target moves 5 cm in any direction
        for axis in range(3):
            for sign in (-1, 1):
                T2 = T.copy()
                T2[axis, 3] += sign * margin
                assert kin.ik(T2), (vp.id, axis, sign)
        # the solution the arm would take from home is away from the elbow and wrist singularities
        q = kin.ik_nearest(T, arm.joints())
        assert abs(math.sin(q[2])) > 0.3 and abs(math.sin(q[4])) > 0.3, (vp.id, q)
    # and the arm really visits them all from home
    with arm:
        times = [arm.move_to(vp.T_world_tool(T_TOOL_CAMERA)) for vp in grid.serpentine()]
        for vp in grid.serpentine()[-1:]:
            np.testing.assert_allclose(arm.tool_pose(), vp.T_world_tool(T_TOOL_CAMERA), atol=1e-9)
    assert all(0 < t < 5 for t in times)


def test_named_and_listed_subsets():
    shelf, tote = WorkcellSpec.shelf_bin(), WorkcellSpec.tote()
    assert make_grid(shelf, "full").ids == list(range(15))
    assert make_grid(shelf, "five").ids == [0, 4, 7, 10, 14]
    assert make_grid(shelf, "center").ids == [7]
    assert make_grid(tote, "full").ids == list(range(18))
    assert make_grid(tote, "ten").ids == [0, 2, 4, 6, 8, 9, 11, 13, 15, 17]
    assert make_grid(tote, "two").ids == [7, 13]
    g = make_grid(shelf, " 0, 3,7 ")
    assert g.ids == [0, 3, 7] and g.name == "0,3,7"
    # a subset viewpoint is the same station as in the full grid
    full = make_grid(tote)
    np.testing.assert_array_equal(
        make_grid(tote, "two").by_id(13).T_world_camera, full.by_id(13).T_world_camera
    )
    with pytest.raises(CalibrationError, match="known: full, five, center"):
        make_grid(shelf, "ten")
    with pytest.raises(CalibrationError, match="known: full, ten, two"):
        make_grid(tote, "five")
    with pytest.raises(CalibrationError, match=r"0\.\.14.*\[15\]"):
        make_grid(shelf, "3,15")
    with pytest.raises(CalibrationError, match="distinct"):
        make_grid(shelf, "3,3")


def test_check_grid_names_the_viewpoint_outside_the_box():
    grid = make_grid(WorkcellSpec.shelf_bin())
    moved = grid.by_id(3)
    moved.T_world_camera = make_pose(
        moved.T_world_camera[:3, :3], moved.T_world_camera[:3, 3] + [0, 0, 1.0]
    )
    arm = SimArm()
    q0 = arm.joints()
    with pytest.raises(CalibrationError) as e:
        check_grid(grid, arm, T_TOOL_CAMERA)
    msg = str(e.value)
    assert "viewpoint 3 (row 0, col 3)" in msg and "outside the workspace box" in msg
    assert "1 of 15" in msg and "viewpoint 2 " not in msg
    np.testing.assert_array_equal(arm.joints(), q0)  # nothing moved


def test_check_grid_names_unreachable_viewpoints():
    # a bin 1.2 m further away: the box is wide open, the UR5e's reach is not
    far = WorkcellSpec("shelf_bin", "far", (0.27, 0.43, 0.22), make_pose(t=[0.0, 2.2, 0.3]))
    arm = SimArm(workspace={"min_xyz": (-3, -3, -3), "max_xyz": (3, 3, 3)})
    with pytest.raises(CalibrationError, match=r"15 of 15 .*viewpoint 0 .*no inverse-kinematics"):
        check_grid(make_grid(far), arm, T_TOOL_CAMERA)


def test_grid_dict_round_trip():
    for wc, subset in ((WorkcellSpec.shelf_bin(), "five"), (WorkcellSpec.tote(), "full")):
        grid = make_grid(wc, subset)
        back = ViewpointGrid.from_dict(json.loads(json.dumps(grid.to_dict())))
        assert (back.name, back.workcell_kind, back.rows, back.cols, back.ids) == (
            grid.name,
            grid.workcell_kind,
            grid.rows,
            grid.cols,
            grid.ids,
        )
        for a, b in zip(grid, back, strict=True):
            assert (a.row, a.col) == (b.row, b.col)
            np.testing.assert_array_equal(a.T_world_camera, b.T_world_camera)
    with pytest.raises(CalibrationError, match="missing 'rows'"):
        ViewpointGrid.from_dict({"name": "x", "workcell_kind": "tote", "cols": 6, "viewpoints": []})


def test_grid_follows_a_moved_workcell():
    wc = WorkcellSpec.tote()
    T_shift = make_pose(Rotation.from_euler("z", 0.3).as_matrix(), [0.05, -0.02, 0.01])
    moved = WorkcellSpec("tote", "tote", wc.size, T_shift @ wc.T_world_workcell)
    for a, b in zip(make_grid(wc), make_grid(moved), strict=True):
        np.testing.assert_allclose(b.T_world_camera, T_shift @ a.T_world_camera, atol=1e-12)


def test_default_camera_mount():
    T = default_T_tool_camera()
    np.testing.assert_array_equal(T[:3, :3], np.eye(3))  # z along tool z, x along tool x
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.06])


def _hand_eye_stations(T_tool_camera, n=12, seed=0, noise_t=0.0, noise_r=0.0):
    rng = np.random.default_rng(seed)
    T_world_target = make_pose(Rotation.from_euler("x", math.pi).as_matrix(), [0.0, 0.6, 0.0])
    tools, targets = [], []
    for _ in range(n):
        R = Rotation.from_rotvec(rng.normal(0, 0.3, 3)) * Rotation.from_euler("x", math.pi)
        T_world_tool = make_pose(R.as_matrix(), [0.0, 0.6, 0.45] + rng.normal(0, 0.05, 3))
        T_ct = invert(T_world_tool @ T_tool_camera) @ T_world_target
        if noise_t or noise_r:
            dR = Rotation.from_rotvec(rng.normal(0, noise_r, 3)).as_matrix()
            T_ct = make_pose(dR @ T_ct[:3, :3], T_ct[:3, 3] + rng.normal(0, noise_t, 3))
        tools.append(T_world_tool)
        targets.append(T_ct)
    return tools, targets


def test_hand_eye_recovers_a_known_mount():
    truth = make_pose(
        Rotation.from_euler("xyz", [0.05, -0.1, 1.5]).as_matrix(), [0.03, -0.045, 0.07]
    )
    tools, targets = _hand_eye_stations(truth)
    for method in ("park", "tsai", "daniilidis"):
        est = calibrate_hand_eye(tools, targets, method=method)
        assert np.linalg.norm(est[:3, 3] - truth[:3, 3]) < 1e-6, method
        assert rotation_angle(est, truth) < 1e-6, method
    dt, dr = hand_eye_residuals(tools, targets, est)
    assert dt < 1e-6 and dr < 1e-6
    dt_wrong, _ = hand_eye_residuals(tools, targets, default_T_tool_camera())
    assert dt_wrong > 0.01
    # with board-detection noise (0.5 mm, 0.1 deg) it stays within a few mm and tenths of a deg
    tools, targets = _hand_eye_stations(
        truth, n=20, seed=1, noise_t=5e-4, noise_r=math.radians(0.1)
    )
    est = calibrate_hand_eye(tools, targets)
    assert np.linalg.norm(est[:3, 3] - truth[:3, 3]) < 3e-3
    assert rotation_angle(est, truth) < math.radians(0.5)


def test_hand_eye_refuses_bad_input():
    tools, targets = _hand_eye_stations(default_T_tool_camera(), n=4)
    with pytest.raises(CalibrationError, match="at least 3"):
        calibrate_hand_eye(tools[:2], targets[:2])
    with pytest.raises(CalibrationError, match="as many"):
        calibrate_hand_eye(tools, targets[:3])
    with pytest.raises(CalibrationError, match="unknown hand-eye method"):
        calibrate_hand_eye(tools, targets, method="magic")
    same = [tools[0] @ make_pose(t=[0.01 * i, 0, 0]) for i in range(4)]
    with pytest.raises(CalibrationError, match="tilt"):
        calibrate_hand_eye(same, targets)
    with pytest.raises(CalibrationError, match="rigid"):
        calibrate_hand_eye([np.eye(3)] * 4, targets)
