"""URArm through the real ur_rtde client against the shipped UR controller simulator.

ur_rtde 1.6.5 always uses ports 30004/29999/30003 and its constructors hold the GIL while
they wait for the controller, so the simulator runs in a child process
(`URControllerProcess`) and these tests use the real ports one after another. Raw-protocol
tests (no ur_rtde) run an in-process `URControllerSim` on free ports. The tests need the
three ports to themselves: run them serially, not beside another simulated controller.

No test here bounds a duration: faults are triggered at a state (a fraction of a motion's
path, in the controller itself) and waits poll a state with a generous timeout, so a busy
machine only makes the tests slower. The arms get patient timeouts (PATIENT) for the same
reason: URArm's defaults are meant for a real controller, not a starved simulator.
"""

from __future__ import annotations

import math
import socket
import struct
import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robot_io.devices import WorkspaceBox, make_arm
from robot_io.errors import (
    ConnectionLostError,
    OutsideWorkspaceError,
    ProtectiveStopError,
    RobotIOError,
    UnreachableTargetError,
)
from robot_io.motion_profile import trapezoid_fraction, trapezoid_time
from robot_io.poses import (
    from_xyz_rotvec,
    make_pose,
    rotation_angle,
    to_xyz_rotvec,
    translation_distance,
)
from robot_io.sim.kinematics import UR5eKinematics
from robot_io.sim.ur_controller import URControllerProcess, URControllerSim
from tests.waiting import wait_until

pytest.importorskip("rtde_control", reason="ur_rtde is not installed (pip install 'robolabel[ur]')")

from robot_io.backends.ur import URArm, URArmConfig, probe_controller  # noqa: E402

HOST = "127.0.0.1"
TIME_SCALE = 0.2  # simulated motions take a fifth of their real duration
PATIENT = {"command_timeout_s": 60.0, "data_timeout_s": 10.0}
HOME = [-math.pi / 2, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0]
KIN = UR5eKinematics()


def _start_with_retry(sim: URControllerProcess, wait_s: float = 120.0) -> None:
    """The real ports may still be held by another test's controller for a moment."""

    def started() -> bool:
        try:
            sim.start()
        except RobotIOError:
            return False
        return True

    wait_until(started, "the simulated controller to start on the real ports", wait_s, 0.5)


@pytest.fixture(scope="module")
def controller():
    sim = URControllerProcess(time_scale=TIME_SCALE)
    _start_with_retry(sim)
    yield sim
    sim.stop()


@pytest.fixture
def sim(controller):
    """The module's controller, running, at home, with no stop and an empty command log."""
    if not controller.is_running:
        _start_with_retry(controller)
    controller.clear_protective_stop()
    controller.set_joints(HOME)
    controller.clear_commands()
    yield controller
    assert "Traceback" not in controller.stderr_text(), controller.stderr_text()


@pytest.fixture
def arm(sim):
    a = URArm(URArmConfig(host=HOST, **PATIENT))
    a.connect()
    yield a
    a.disconnect()


def _offset(T: np.ndarray, dxyz, rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += dxyz
    out[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix() @ T[:3, :3]
    return out


def _motion_names(sim) -> list[str]:
    return [c["name"] for c in sim.commands() if c["name"] in ("moveL", "moveJ")]


# ---------------------------------------------------------------- ur_rtde end to end


@pytest.mark.timeout(60)
def test_connect_movel_movej_read_back(sim, arm):
    assert arm.is_connected and arm.controller_version[:2] == (5, 11)
    T0 = arm.tool_pose()
    assert translation_distance(T0, KIN.fk(HOME)) < 1e-9
    np.testing.assert_allclose(arm.joints(), HOME, atol=1e-12)

    target = _offset(T0, [0.06, -0.04, -0.10], [0.0, 0.0, 0.25])
    arm.move_to(target)
    after = sim.state()  # move_to returned after the motion, not before: nothing moves
    assert not after["moving"], after["motion_fraction"]
    T = arm.tool_pose()
    assert translation_distance(T, target) < 1e-6
    assert rotation_angle(T, target) < 1e-6
    assert translation_distance(sim.tool_pose(), target) < 1e-6  # the controller agrees
    # the commanded caps were honoured: trapezoid over the 0.1253 m line at 0.25 m/s, 0.5 m/s^2
    d = float(np.linalg.norm([0.06, -0.04, -0.10]))
    expected = trapezoid_time(max(d, 0.1 * 0.25), 0.25, 0.5) * TIME_SCALE
    ran = sim.state()["last_motion"]
    assert ran["kind"] == "moveL" and ran["length"] == pytest.approx(d, rel=1e-9)
    assert ran["duration"] == pytest.approx(expected, rel=1e-9)
    moves = [c for c in sim.commands() if c["name"] == "moveL"]
    assert len(moves) == 1 and moves[0]["doubles"][6:8] == [0.25, 0.5]
    assert moves[0]["int1"] == 1  # sent asynchronously, watched by URArm

    q = arm.joints()
    q[0] += 0.3
    q[5] -= 0.4
    arm.move_joints(q)
    after = sim.state()
    assert not after["moving"], after["motion_fraction"]
    np.testing.assert_allclose(arm.joints(), q, atol=1e-9)
    assert translation_distance(arm.tool_pose(), KIN.fk(q)) < 1e-9
    ran = sim.state()["last_motion"]
    assert ran["kind"] == "moveJ" and ran["length"] == pytest.approx(0.4, rel=1e-9)
    assert ran["duration"] == pytest.approx(trapezoid_time(0.4, 1.0, 1.0) * TIME_SCALE)
    assert _motion_names(sim) == ["moveL", "moveJ"]


@pytest.mark.timeout(60)
def test_stop_script_disconnect_reconnect(sim):
    arm = URArm(URArmConfig(host=HOST, **PATIENT))
    arm.connect()
    scripts = sim.state()["scripts_received"]
    assert sim.state()["runtime_state"] == 2
    arm.disconnect()
    assert not arm.is_connected
    state = sim.state()
    assert state["runtime_state"] == 1  # stopScript reached the controller
    assert sim.commands()[-1]["name"] == "stopScript"
    with pytest.raises(RobotIOError, match="not connected"):
        arm.tool_pose()

    arm.connect()  # the same object connects again and uploads a fresh script
    try:
        assert sim.state()["scripts_received"] == scripts + 1
        target = _offset(arm.tool_pose(), [0.0, 0.0, -0.05])
        arm.move_to(target)
        assert translation_distance(arm.tool_pose(), target) < 1e-6
    finally:
        arm.disconnect()


@pytest.mark.timeout(60)
def test_outside_workspace_refused_before_anything_is_sent(sim, arm):
    q_before = sim.joints()
    sim.clear_commands()
    far = make_pose(t=[0.0, 1.5, 0.3])
    with pytest.raises(OutsideWorkspaceError, match=r"outside the workspace box.*nothing was sent"):
        arm.move_to(far)
    with pytest.raises(OutsideWorkspaceError):
        arm.check_reachable(far, "view-03")
    assert sim.commands() == []
    np.testing.assert_array_equal(sim.joints(), q_before)


@pytest.mark.timeout(60)
def test_narrow_box_from_config_dict(sim):
    arm = make_arm(
        "ur",
        {"host": HOST, "workspace": {"min_xyz": [-0.2, 0.3, 0.3], "max_xyz": [0.0, 0.6, 0.6]}}
        | PATIENT,
    )
    assert isinstance(arm, URArm) and arm.workspace == WorkspaceBox(
        (-0.2, 0.3, 0.3), (0.0, 0.6, 0.6)
    )
    with arm:
        sim.clear_commands()
        T0 = arm.tool_pose()
        with pytest.raises(OutsideWorkspaceError):
            arm.move_to(_offset(T0, [0.0, 0.0, -0.2]))  # z 0.29 < 0.3
        assert sim.commands() == []
        # moveJ: the controller's FK puts the target outside the box; no motion is sent
        q = arm.joints()
        q[1] += 0.5
        with pytest.raises(OutsideWorkspaceError, match="nothing was sent"):
            arm.move_joints(q)
        assert _motion_names(sim) == []


@pytest.mark.timeout(60)
def test_unreachable_target_uses_the_controllers_ik(sim, arm):
    inside_box_out_of_reach = make_pose(t=[0.59, 0.79, 0.89])
    with pytest.raises(UnreachableTargetError, match="127.0.0.1"):
        arm.check_reachable(inside_box_out_of_reach, "view-07")
    with pytest.raises(UnreachableTargetError, match="nothing was sent"):
        arm.move_to(inside_box_out_of_reach)
    names = [c["name"] for c in sim.commands()]
    assert names and set(names) == {"getInverseKinematicsHasSolution"}
    arm.check_reachable(arm.tool_pose())  # where it is is reachable


@pytest.mark.timeout(60)
def test_failed_movel_raises_and_next_move_recovers(sim, arm):
    down = arm.tool_pose()[:3, :3]
    a = make_pose(down, [-0.3, 0.05, 0.4])
    b = make_pose(down, [0.3, 0.05, 0.4])  # reachable, but the line passes over the base
    arm.move_to(a)
    arm.check_reachable(b)
    with pytest.raises(RobotIOError, match=r"moveL on the UR controller at 127\.0\.0\.1 failed"):
        arm.move_to(b)
    assert sim.state()["errors"] and "moveL" in sim.state()["errors"][-1]
    assert translation_distance(arm.tool_pose(), a) < 1e-6  # nothing moved
    home = KIN.fk(HOME)
    arm.move_to(home)  # the stopped control script is uploaded again
    assert translation_distance(arm.tool_pose(), home) < 1e-6


@pytest.mark.timeout(60)
def test_protective_stop_raises_and_clears(sim, arm):
    sim.protective_stop()
    wait_until(lambda: arm.is_protective_stopped, "RTDE to report the protective stop")
    T0 = arm.tool_pose()
    with pytest.raises(ProtectiveStopError, match=r"127\.0\.0\.1.*protective stop"):
        arm.move_to(_offset(T0, [0.0, 0.0, -0.03]))
    assert _motion_names(sim) == []
    sim.clear_protective_stop()
    wait_until(lambda: not arm.is_protective_stopped, "RTDE to report the stop cleared")
    target = _offset(T0, [0.0, 0.0, -0.03])
    arm.move_to(target)  # URArm re-uploads the stopped control script
    assert translation_distance(arm.tool_pose(), target) < 1e-6


@pytest.mark.timeout(60)
def test_protective_stop_mid_motion(sim):
    arm = URArm(URArmConfig(host=HOST, **PATIENT))
    with arm:
        T0 = arm.tool_pose()
        target = _offset(T0, [0.0, 0.0, -0.15])
        sim.trigger_at(0.3, "protective stop")  # when the arm is 30% of the way down
        with pytest.raises(ProtectiveStopError, match="during moveL"):
            arm.move_to(target)
        state = sim.state()
        assert state["protective_stop"] and state["stop_reason"] == "protective stop"
        z = sim.tool_pose()[2, 3]
        assert z == pytest.approx(T0[2, 3] - 0.3 * 0.15, abs=1e-4)  # stopped part way


@pytest.mark.timeout(60)
def test_connect_refused_while_protective_stopped(sim):
    sim.protective_stop()
    arm = URArm(URArmConfig(host=HOST, connect_timeout_s=30.0, **PATIENT))  # a busy machine
    with pytest.raises(ProtectiveStopError, match="PROTECTIVE_STOP"):
        arm.connect()
    assert not arm.is_connected


@pytest.mark.timeout(90)
def test_controller_stopped_mid_session_then_back(sim):
    arm = URArm(URArmConfig(host=HOST, **PATIENT))
    arm.connect()
    T0 = arm.tool_pose()
    sim.stop()
    wait_until(lambda: not arm.is_connected, "ur_rtde to notice the controller is gone")
    with pytest.raises(ConnectionLostError, match=r"127\.0\.0\.1 before moveL.*nothing was sent"):
        arm.move_to(_offset(T0, [0.0, 0.0, -0.05]))
    assert not arm.is_connected
    with pytest.raises(ConnectionLostError, match="no UR controller answers at 127.0.0.1:29999"):
        URArm(URArmConfig(host=HOST, connect_timeout_s=1.0)).connect()

    _start_with_retry(sim)  # the controller is back (a fresh one, at its home pose)
    again = URArm(URArmConfig(host=HOST, **PATIENT))
    with again:
        target = _offset(again.tool_pose(), [0.02, 0.0, -0.05])
        again.move_to(target)
        assert translation_distance(again.tool_pose(), target) < 1e-6
    arm.connect()  # the first object reconnects too
    arm.disconnect()


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_controller_lost_during_motion(sim):
    arm = URArm(URArmConfig(host=HOST, **PATIENT))
    arm.connect()
    try:
        target = _offset(arm.tool_pose(), [0.0, 0.0, -0.15])
        sim.trigger_at(0.3, "shutdown")  # the controller goes away with the arm part way
        with pytest.raises(ConnectionLostError, match=r"127\.0\.0\.1.*during moveL"):
            arm.move_to(target)
        assert not arm.is_connected
    finally:
        arm.disconnect()
    wait_until(lambda: not sim.is_running, "the controller process to exit after its shutdown")
    _start_with_retry(sim)


@pytest.mark.timeout(60)
def test_dashboard_without_rtde_is_refused_before_ur_rtde_runs(controller):
    """A host whose dashboard answers but whose RTDE port does not must fail fast: ur_rtde's
    own handshake would block (it has no read timeout and keeps the GIL)."""
    controller.stop()
    with URControllerSim(rtde_port=0, script_port=0) as only_dashboard:  # 29999 real
        # nothing listens at the RTDE port: refused at once, however long the timeout
        arm = URArm(URArmConfig(host=HOST, connect_timeout_s=30.0))
        with pytest.raises(ConnectionLostError, match="answers its dashboard but not RTDE"):
            arm.connect()
        assert not arm.is_connected
        assert only_dashboard.state()["scripts_received"] == 0  # ur_rtde never ran


def test_factory_builds_without_connecting():
    arm = make_arm("ur", {"host": "192.0.2.10", "speed": 0.1})
    assert isinstance(arm, URArm) and not arm.is_connected
    assert arm.config.host == "192.0.2.10" and arm.config.speed == 0.1
    arm.check_reachable(make_pose(t=[0.0, 0.5, 0.4]))  # not connected: the box only
    with pytest.raises(OutsideWorkspaceError):
        arm.check_reachable(make_pose(t=[0.0, 0.5, 2.0]))
    with pytest.raises(RobotIOError, match="not connected"):
        arm.move_to(make_pose(t=[0.0, 0.5, 0.4]))
    with pytest.raises(RobotIOError, match="0 < speed <= 3.0"):
        URArmConfig(speed=5.0)


# ------------------------------------------------------------ raw protocol, no ur_rtde


def _recv_msg(s: socket.socket) -> tuple[int, bytes]:
    head = b""
    while len(head) < 3:
        head += s.recv(3 - len(head))
    size, kind = struct.unpack(">HB", head)
    body = b""
    while len(body) < size - 3:
        body += s.recv(size - 3 - len(body))
    return kind, body


def _send_msg(s: socket.socket, kind: int, payload: bytes = b"") -> None:
    s.sendall(struct.pack(">HB", len(payload) + 3, kind) + payload)


@pytest.mark.timeout(60)
def test_raw_rtde_handshake_stream_and_dashboard():
    with URControllerSim(rtde_port=0, dashboard_port=0, script_port=0, frequency=500.0) as sim:
        with socket.create_connection((HOST, sim.ports["dashboard"]), timeout=5) as d:
            f = d.makefile("rwb")
            assert f.readline().startswith(b"Connected: Universal Robots Dashboard Server")
            for cmd, answer in [
                (b"PolyscopeVersion", rb"URSoftware 5\.11\.1\.\d+"),
                (b"get serial number", rb"\d+$"),
                (b"robotmode", rb"Robotmode: RUNNING$"),
                (b"safetystatus", rb"Safetystatus: NORMAL$"),
            ]:
                f.write(cmd + b"\n")
                f.flush()
                import re

                assert re.match(answer, f.readline().strip()), cmd

        with socket.create_connection((HOST, sim.ports["rtde"]), timeout=5) as s:
            _send_msg(s, ord("V"), struct.pack(">H", 2))
            assert _recv_msg(s) == (ord("V"), b"\x01")
            _send_msg(s, ord("v"))
            kind, body = _recv_msg(s)
            assert struct.unpack(">IIII", body)[:2] == (5, 11)
            names = "timestamp,actual_q,actual_TCP_pose,runtime_state,safety_status_bits,"
            names += "joint_mode,output_int_register_0,"
            _send_msg(s, ord("O"), struct.pack(">d", 500.0) + names.encode())
            kind, body = _recv_msg(s)
            assert kind == ord("O")
            assert body[1:].decode() == "DOUBLE,VECTOR6D,VECTOR6D,UINT32,UINT32,VECTOR6INT32,INT32"
            _send_msg(s, ord("I"), b"input_int_register_0,input_double_register_0,")
            kind, body = _recv_msg(s)
            assert body == b"\x01INT32,DOUBLE"
            _send_msg(s, ord("S"))
            assert _recv_msg(s) == (ord("S"), b"\x01")
            fmt = struct.Struct(">BdddddddddddddIIiiiiiii")
            stamps = []
            while len(stamps) < 150:  # the socket's 5 s timeout ends a stalled stream
                kind, body = _recv_msg(s)
                assert kind == ord("U") and len(body) == fmt.size
                v = fmt.unpack(body)
                stamps.append(v[1])
            q, pose = np.array(v[2:8]), np.array(v[8:14])
            assert v[14] == 1 and v[15] == 1  # STOPPED (no script yet), normal safety
            np.testing.assert_allclose(q, sim.joints())
            assert translation_distance(from_xyz_rotvec(pose), KIN.fk(q)) < 1e-12
            assert np.all(np.diff(stamps) > 0)  # a new sample every time, never a repeat
            _send_msg(s, ord("P"))


class _GatedKinematics:
    """UR5e kinematics whose IK, when called by the controller loop (planning a move),
    waits for `release`: the planning of a long path takes as long as the test wants."""

    def __init__(self):
        self.inner = UR5eKinematics()
        self.planning = threading.Event()
        self.release = threading.Event()

    def fk(self, q):
        return self.inner.fk(q)

    def ik_nearest(self, T, q_ref):
        if threading.current_thread().name == "ur-sim-controller":
            self.planning.set()
            self.release.wait(120)
        return self.inner.ik_nearest(T, q_ref)


@pytest.mark.timeout(120)
def test_stream_keeps_flowing_while_a_move_is_planned():
    """IK along a long moveL path runs outside the controller's lock: while the planner is
    held inside IK, samples keep coming and the state stays readable (ur_rtde gives up on
    a stream that stalls for 2.5 s)."""
    kin = _GatedKinematics()
    with URControllerSim(rtde_port=0, dashboard_port=0, script_port=0, kinematics=kin) as sim:
        sim.robot.receive_script("def rtde_control():\nend")  # the control script runs
        target = to_xyz_rotvec(_offset(sim.tool_pose(), [0.0, 0.0, -0.1]))
        with socket.create_connection((HOST, sim.ports["rtde"]), timeout=60) as s:
            _send_msg(s, ord("V"), struct.pack(">H", 2))
            _recv_msg(s)
            _send_msg(s, ord("O"), struct.pack(">d", 500.0) + b"timestamp,")
            _recv_msg(s)
            _send_msg(s, ord("S"))
            _recv_msg(s)
            args = [*target, 0.25, 0.5]
            sim.robot.apply_inputs(
                [(f"input_double_register_{i}", v) for i, v in enumerate(args)]
                + [("input_int_register_1", 1), ("input_int_register_0", 3)]  # async moveL
            )
            assert kin.planning.wait(120), "the controller never started planning the moveL"
            stamps = []
            while len(stamps) < 100:  # all of them arrive while the planner is held
                kind, body = _recv_msg(s)
                if kind == ord("U"):
                    stamps.append(struct.unpack_from(">d", body, 1)[0])
            state = sim.state()  # the lock is free too
            assert state["last_motion"] is None and not kin.release.is_set()
            assert np.all(np.diff(stamps) > 0)
            kin.release.set()
            wait_until(lambda: sim.state()["last_motion"] is not None, "the moveL to start")
            _send_msg(s, ord("P"))


def test_probe_controller_without_ur_rtde():
    with URControllerSim(rtde_port=0, dashboard_port=0, script_port=0) as sim:
        info = probe_controller(HOST, 2.0, port=sim.ports["dashboard"])
        port = sim.ports["dashboard"]
    assert info["version_text"].startswith("URSoftware 5.11.1")
    assert info["serial"].isdigit() and info["safety"] == "Safetystatus: NORMAL"
    with pytest.raises(ConnectionLostError, match=f"no UR controller answers at 127.0.0.1:{port}"):
        probe_controller(HOST, 0.5, port=port)  # that simulator is gone


def test_trapezoid_profile():
    assert trapezoid_time(0.0, 0.25, 0.5) == 0.0
    # cruise: 0.3 m at 0.25 m/s, 0.5 m/s^2 -> 0.3/0.25 + 0.25/0.5
    assert trapezoid_time(0.3, 0.25, 0.5) == pytest.approx(1.7)
    # triangular: 0.1 m never reaches 0.25 m/s -> 2 sqrt(0.1/0.5)
    assert trapezoid_time(0.1, 0.25, 0.5) == pytest.approx(2 * math.sqrt(0.2))
    for length in (0.1, 0.3):
        total = trapezoid_time(length, 0.25, 0.5)
        s = [trapezoid_fraction(t, length, 0.25, 0.5) for t in np.linspace(0, total, 200)]
        assert s[0] == 0.0 and s[-1] == 1.0 and np.all(np.diff(s) >= 0)
        mid = trapezoid_fraction(total / 2, length, 0.25, 0.5)
        assert mid == pytest.approx(0.5, abs=1e-9)  # symmetric profile
