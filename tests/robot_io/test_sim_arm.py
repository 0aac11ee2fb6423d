"""The simulated UR5e: FK/IK round trips, workspace and reach refusals, motion time,
repeatability statistics, the factory."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robot_io.devices import WorkspaceBox, make_arm
from robot_io.errors import OutsideWorkspaceError, RobotIOError, UnreachableTargetError
from robot_io.motion_profile import trapezoid_time
from robot_io.poses import invert, make_pose, rotation_angle, translation_distance
from robot_io.sim.arm import SimArm, SimArmConfig
from robot_io.sim.kinematics import UR5eKinematics

KIN = UR5eKinematics()


def _random_regular_configs(n: int, seed: int = 0, span: float = 2 * math.pi) -> np.ndarray:
    """n joint vectors in [-span, span] away from the three UR singularities (wrist q5 = 0,
    elbow straight q3 = 0/pi, wrist center on the shoulder-offset cylinder), where IK is
    ill-conditioned and a 1e-6 recovery bound is not meaningful."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        q = rng.uniform(-span, span, 6)
        if abs(math.sin(q[4])) < 0.05 or abs(math.sin(q[2])) < 0.05:
            continue
        T = KIN.fk(q)
        p05 = T[:3, 3] - KIN.d[5] * T[:3, 2]
        if math.hypot(p05[0], p05[1]) < KIN.d[3] + 0.01:
            continue
        out.append(q)
    return np.array(out)


def test_fk_zero_pose_matches_published_ur5e():
    # UR5e at all-zero joints: flange at (-a2 - a3 ... ) = (-0.8172, -0.2329, 0.0628) m.
    T = KIN.fk(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [-0.8172, -0.2329, 0.0628], atol=1e-4)
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_fk_ik_round_trip_over_random_configs():
    configs = _random_regular_configs(300)
    n_solutions = []
    for q in configs:
        T = KIN.fk(q)
        sols = KIN.ik(T)
        assert 1 <= len(sols) <= 8
        n_solutions.append(len(sols))
        for s in sols:
            assert np.all(s >= -math.pi) and np.all(s < math.pi), s
            F = KIN.fk(s)
            assert np.linalg.norm(F[:3, 3] - T[:3, 3]) < 1e-6
            assert rotation_angle(F, T) < 1e-6
        # the nearest solution is q itself, including its 2 pi multiples (q spans +-2 pi)
        q_near = KIN.ik_nearest(T, q)
        np.testing.assert_allclose(q_near, q, atol=1e-6)
    # most generic poses have all 8 solutions
    assert np.mean(np.array(n_solutions) == 8) > 0.5


def test_ik_nearest_prefers_the_2pi_equivalent_inside_limits():
    q = np.array([-1.2, -1.7, 1.9, -1.8, -1.5, -0.3])
    T = KIN.fk(q)
    ref = q.copy()
    ref[5] += 2 * math.pi - 0.05  # joint 6 wound one turn further
    near = KIN.ik_nearest(T, ref)
    assert near[5] == pytest.approx(q[5] + 2 * math.pi, abs=1e-6)
    np.testing.assert_allclose(near[:5], q[:5], atol=1e-6)
    # with limits +-pi on joint 6 the wound solution is not allowed: another one is chosen
    lim = ((-2 * math.pi,) * 5 + (-math.pi,), (2 * math.pi,) * 5 + (math.pi,))
    tight = UR5eKinematics(joint_limits=lim)
    q_tight = tight.ik_nearest(T, ref)
    assert tight.within_limits(q_tight) and abs(q_tight[5]) <= math.pi
    assert translation_distance(tight.fk(q_tight), T) < 1e-6
    assert rotation_angle(tight.fk(q_tight), T) < 1e-6


def test_unreachable_target_raises_with_the_pose():
    T = make_pose(t=[0.9, 0.9, 0.9])  # 1.5 m from the shoulder, reach is 0.82 m (+ wrist)
    assert KIN.ik(T) == []
    with pytest.raises(UnreachableTargetError, match=r"\[0.9, 0.9, 0.9\]"):
        KIN.ik_nearest(T, np.zeros(6))
    # wrist center on the base axis: inside the shoulder-offset cylinder
    T_axis = make_pose(t=[0.0, 0.0, 0.5 + KIN.d[5]])
    T_axis[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tool z down, wrist center at (0, 0, 0.5)
    assert KIN.ik(T_axis) == []

    arm = SimArm(SimArmConfig(workspace=WorkspaceBox((-2, -2, -2), (2, 2, 2))))
    with arm:
        q0 = arm.joints()
        with pytest.raises(UnreachableTargetError, match="target"):
            arm.move_to(T)
        np.testing.assert_array_equal(arm.joints(), q0)
        assert arm.moves == 0


def test_outside_workspace_refused_before_anything_moves():
    arm = SimArm()
    with arm:
        q0, T0 = arm.joints(), arm.tool_pose()
        true0 = arm.true_tool_pose()
        T = arm.tool_pose()
        T[2, 3] = arm.workspace.min_xyz[2] - 0.05  # reachable by the arm, below the box
        assert KIN.ik(T), "the target must be kinematically reachable for this test"
        with pytest.raises(OutsideWorkspaceError, match="outside the workspace box"):
            arm.move_to(T)
        with pytest.raises(OutsideWorkspaceError):
            arm.check_reachable(T, "viewpoint 9")
        np.testing.assert_array_equal(arm.joints(), q0)
        np.testing.assert_array_equal(arm.tool_pose(), T0)
        np.testing.assert_array_equal(arm.true_tool_pose(), true0)
        assert arm.motion_time_total == 0.0 and arm.moves == 0


def test_move_requires_connection_and_joint_moves_check_limits_and_box():
    arm = SimArm()
    target = arm.tool_pose() @ make_pose(t=[0.02, 0.0, 0.0])
    with pytest.raises(RobotIOError, match="not connected"):
        arm.move_to(target)
    with arm:
        assert arm.is_connected
        q = arm.joints()
        with pytest.raises(UnreachableTargetError, match="joints within"):
            arm.move_joints(q + np.array([0, 0, 0, 0, 0, 7.0]))
        q_out = q.copy()
        q_out[1] = 0.0  # upper arm horizontal: flange ~0.8 m out, past the box
        with pytest.raises(OutsideWorkspaceError, match="nothing moved"):
            arm.move_joints(q_out)
        np.testing.assert_array_equal(arm.joints(), q)
        q_ok = q + np.array([0.1, 0, 0, 0, 0, 0.2])
        assert arm.move_joints(q_ok) > 0
        np.testing.assert_allclose(arm.joints(), q_ok)
    assert not arm.is_connected


def test_trapezoid_profile():
    v, a = 0.25, 1.2
    assert trapezoid_time(0.0, v, a) == 0.0
    d_short = 0.01  # below v^2 / a = 0.052 m: triangular, 2 sqrt(d / a)
    assert trapezoid_time(d_short, v, a) == pytest.approx(2 * math.sqrt(d_short / a))
    assert trapezoid_time(0.5, v, a) == pytest.approx(0.5 / v + v / a)
    # continuous at the switch
    d_sw = v * v / a
    assert trapezoid_time(d_sw * (1 - 1e-9), v, a) == pytest.approx(trapezoid_time(d_sw, v, a))


def test_motion_time_grows_with_distance_and_respects_limits():
    cfg = SimArmConfig()
    times, dists = [], []
    for d in (0.005, 0.02, 0.05, 0.1, 0.2, 0.3):
        arm = SimArm(cfg)
        with arm:
            T0 = arm.tool_pose()
            T = T0.copy()
            T[0, 3] += d  # straight along world x, same orientation
            q0 = arm.joints()
            t = arm.move_to(T)
            assert t == pytest.approx(arm.last_motion_time) and t == arm.motion_time_total
            dists.append(translation_distance(T0, arm.tool_pose()))
            assert dists[-1] == pytest.approx(d, abs=1e-9)
            # average speeds never exceed the limits (peak >= average for any profile)
            assert d / t <= cfg.max_linear_speed + 1e-12
            assert np.all(np.abs(arm.joints() - q0) / t <= cfg.max_joint_speed + 1e-12)
            # and at least the linear trapezoid time
            assert t >= trapezoid_time(d, cfg.max_linear_speed, cfg.max_linear_accel) - 1e-12
            times.append(t)
    assert all(b > a for a, b in zip(times, times[1:], strict=False)), times
    # long moves are linear-speed bound: 0.3 m at 0.25 m/s plus the ramp
    assert times[-1] == pytest.approx(0.3 / 0.25 + 0.25 / 1.2, rel=0.25)


def test_slow_joint_limits_dominate_motion_time():
    slow = SimArm(SimArmConfig(max_joint_speed=0.1, max_joint_accel=0.5))
    fast = SimArm()
    T = fast.tool_pose() @ make_pose(R=Rotation.from_euler("z", 0.5).as_matrix())  # spin joint 6
    with slow, fast:
        t_slow, t_fast = slow.move_to(T), fast.move_to(T)
    assert t_slow >= trapezoid_time(0.5, 0.1, 0.5) - 1e-9
    assert t_slow > 3 * t_fast


def test_realtime_sleeps_for_the_motion_time():
    slept: list[float] = []
    arm = SimArm(SimArmConfig(realtime=True))
    arm.sleep = slept.append  # a fake clock: record the wait instead of waiting
    fast = SimArm()
    fast.sleep = slept.append
    with arm, fast:
        T = arm.tool_pose()
        T[2, 3] -= 0.01
        t = arm.move_to(T)
        assert slept == [t] and 0.05 < t < 0.5  # one wait, exactly the motion time
        fast.move_to(T)
    assert slept == [t]  # without realtime nothing waits


def _pose_errors(arm: SimArm, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) translation errors (m) and (n, 3) rotation-vector errors (rad) in the tool frame."""
    A = arm.tool_pose()
    B = A @ make_pose(t=[0.03, -0.02, 0.01])
    dt, dr = [], []
    for i in range(n):
        arm.move_to(B if i % 2 == 0 else A)
        E = invert(arm.tool_pose()) @ arm.true_tool_pose()
        dt.append(E[:3, 3])
        dr.append(Rotation.from_matrix(E[:3, :3]).as_rotvec())
    return np.array(dt), np.array(dr)


def test_repeatability_statistics_match_the_config():
    cfg = SimArmConfig(seed=3)  # UR5e: +-0.03 mm
    arm = SimArm(cfg)
    with arm:
        dt, dr = _pose_errors(arm, 1500)
    assert cfg.sigma_t == pytest.approx(1e-5) and cfg.sigma_r == pytest.approx(1e-5 / 0.3)
    std_t = dt.std(axis=0)
    np.testing.assert_allclose(std_t, cfg.sigma_t, rtol=0.1)
    np.testing.assert_allclose(dt.mean(axis=0), 0.0, atol=4 * cfg.sigma_t / math.sqrt(1500))
    np.testing.assert_allclose(dr.std(axis=0), cfg.sigma_r, rtol=0.1)
    # about 99.7 % of the per-axis errors inside the +-0.03 mm spec
    inside = np.mean(np.abs(dt) <= cfg.repeatability_m)
    assert 0.99 < inside < 0.9995
    # fresh error per move: consecutive errors are uncorrelated, not a fixed offset
    corr = np.corrcoef(dt[:-1, 0], dt[1:, 0])[0, 1]
    assert abs(corr) < 0.1


def test_repeatability_is_configurable_and_zero_means_exact():
    big = SimArm(SimArmConfig(repeatability_m=3e-3, rotation_lever_m=1.0, seed=1))
    with big:
        dt, dr = _pose_errors(big, 400)
    np.testing.assert_allclose(dt.std(axis=0), 1e-3, rtol=0.15)
    np.testing.assert_allclose(dr.std(axis=0), 1e-3, rtol=0.15)
    exact = SimArm(SimArmConfig(repeatability_m=0.0))
    with exact:
        exact.move_to(exact.tool_pose() @ make_pose(t=[0.01, 0, 0]))
        np.testing.assert_allclose(exact.true_tool_pose(), exact.tool_pose(), atol=1e-15)
    # same seed, same errors
    a, b = SimArm(SimArmConfig(seed=7)), SimArm(SimArmConfig(seed=7))
    with a, b:
        T = a.tool_pose() @ make_pose(t=[0.0, 0.02, 0])
        a.move_to(T)
        b.move_to(T)
        np.testing.assert_array_equal(a.true_tool_pose(), b.true_tool_pose())


def test_factory_builds_sim_arm_from_options():
    arm = make_arm(
        "sim",
        {
            "workspace": {"min_xyz": [-0.5, -0.1, -0.2], "max_xyz": [0.5, 0.7, 0.8]},
            "repeatability_m": 1e-4,
            "seed": 5,
        },
    )
    assert isinstance(arm, SimArm)
    assert arm.workspace.max_xyz == (0.5, 0.7, 0.8)
    assert arm.config.sigma_t == pytest.approx(1e-4 / 3)
    with pytest.raises(RobotIOError, match="unknown option"):
        make_arm("sim", {"speed": 1.0})
    with pytest.raises(RobotIOError, match="home_joints"):
        SimArm(SimArmConfig(home_joints=(0.0, 0.0, 0.0)))
