"""URArm: a Universal Robots arm over RTDE, through ur_rtde's control and receive interfaces.

The tool frame is the controller's TCP (set on the pendant; the flange when none is set),
the world frame is the robot base frame, poses travel as UR pose vectors
[x, y, z, rx, ry, rz] (meters, axis-angle). Every motion is checked against the workspace
box before anything is sent, then run as an asynchronous moveL/moveJ that this class
watches itself: the connection (both interfaces, and that samples keep arriving), the
safety status (protective and emergency stop), the control script and a deadline derived
from the commanded speed and acceleration. ur_rtde's own blocking calls would instead wait
up to 300 s on a controller that went away, with stale state.

What ur_rtde 1.6.5 does that shapes this module (observed against
`robot_io.sim.ur_controller`):
- its constructors keep the Python GIL while they wait for the controller's handshake, and
  a handshake read has no timeout; `connect()` therefore first checks the dashboard
  (29999) and the RTDE port (30004) with plain sockets and timeouts, and refuses a robot
  in a protective stop before constructing anything;
- `getForwardKinematics(q, tcp_offset)` sends an all-zero `tcp_offset` as "no offset" and
  the control script then reads the offset from whatever registers 6..11 last held; the
  offset sent here carries a 1e-300 rad rotation (the identity in double precision);
- after a protective stop the control script has stopped; once the stop is cleared (pendant
  or dashboard `unlock protective stop`) the next motion re-uploads it.

Drivers never print; ur_rtde itself writes connection trouble to stdout/stderr.
"""

from __future__ import annotations

import contextlib
import re
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robot_io.devices import Arm, WorkspaceBox
from robot_io.errors import (
    ConnectionLostError,
    OutsideWorkspaceError,
    ProtectiveStopError,
    RobotIOError,
    UnreachableTargetError,
)
from robot_io.motion_profile import trapezoid_time
from robot_io.poses import from_xyz_rotvec, rotation_angle, to_xyz_rotvec

DASHBOARD_PORT = 29999
RTDE_PORT = 30004
SCRIPT_PORT = 30003
RUNTIME_PLAYING = 2

# What the receive interface streams (ur_rtde's default is every field, ~1.4 kB a sample).
RECEIVE_VARIABLES = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "actual_TCP_pose",
    "actual_TCP_speed",
    "robot_mode",
    "safety_mode",
    "runtime_state",
    "robot_status_bits",
    "safety_status_bits",
]

# ur_rtde's argument ranges (rtde_control_interface.h): moveL m/s, m/s^2; moveJ rad/s, rad/s^2.
_LIMITS = {
    "speed": 3.0,
    "acceleration": 150.0,
    "joint_speed": 3.14,
    "joint_acceleration": 40.0,
}

# Interfaces whose call never returned: kept referenced so that their C++ destructors
# (which join threads that may be stuck in the same call) never run under our feet.
_STUCK: list[Any] = []


@dataclass
class URArmConfig:
    """Options of a UR arm over RTDE (meters, radians, seconds).

    speed/acceleration: moveL tool speed (m/s) and acceleration (m/s^2);
    joint_speed/joint_acceleration: moveJ leading-axis speed (rad/s) and acceleration.
    connect_timeout_s: socket timeout of the pre-flight checks of connect().
    command_timeout_s: how long one request/answer with the control script may take.
    motion_margin_s: slack beyond twice the expected motion time before a move fails.
    data_timeout_s: no new RTDE sample for this long means the connection is lost.
    arrival_tolerance_m / arrival_tolerance_rad: how close the reported pose (joints for
    moveJ) must end to the target; rest_speed: and how slow it must be reported moving by
    then (m/s of the TCP; rad/s of every joint for moveJ): a sample taken in the last
    millimeters of the deceleration is not "arrived".
    check_ik: ask the controller's own inverse kinematics in check_reachable and move_to
    (PolyScope >= 5.10 or >= 3.15; on older controllers only the box is checked).
    settle_s: how long the arm swings after a move is reported done, before a camera on
    the tool sees a still image.
    """

    host: str = "127.0.0.1"
    speed: float = 0.25
    acceleration: float = 0.5
    joint_speed: float = 1.0
    joint_acceleration: float = 1.0
    workspace: WorkspaceBox = field(default_factory=WorkspaceBox)
    frequency: float = 500.0
    connect_timeout_s: float = 5.0
    command_timeout_s: float = 5.0
    motion_margin_s: float = 10.0
    data_timeout_s: float = 1.0
    arrival_tolerance_m: float = 0.002
    arrival_tolerance_rad: float = 0.002
    rest_speed: float = 0.001
    check_ik: bool = True
    settle_s: float = 0.25

    def __post_init__(self) -> None:
        if isinstance(self.workspace, dict):  # from a TOML/JSON config
            self.workspace = WorkspaceBox(**self.workspace)
        self.workspace = WorkspaceBox(
            tuple(float(v) for v in self.workspace.min_xyz),
            tuple(float(v) for v in self.workspace.max_xyz),
        )
        if not self.host:
            raise RobotIOError("expected a UR controller host name or address, got ''")
        for name, hi in _LIMITS.items():
            v = getattr(self, name)
            if not (0.0 < v <= hi):
                raise RobotIOError(f"expected 0 < {name} <= {hi} (ur_rtde's range), got {v}")
        for name in (
            "frequency",
            "connect_timeout_s",
            "command_timeout_s",
            "data_timeout_s",
            "arrival_tolerance_m",
            "arrival_tolerance_rad",
            "rest_speed",
        ):
            if getattr(self, name) <= 0:
                raise RobotIOError(f"expected {name} > 0, got {getattr(self, name)}")


def _parse_version(text: str) -> tuple[int, ...] | None:
    m = re.search(r"(\d+)\.(\d+)\.(\d+)\.(\d+)", text)
    return tuple(int(g) for g in m.groups()) if m else None


def probe_controller(
    host: str, timeout_s: float = 1.0, port: int = DASHBOARD_PORT
) -> dict[str, str]:
    """Ask a UR controller's dashboard server (29999) who it is, with plain sockets.

    Returns {"host", "version_text", "serial", "safety", "robot_mode", "remote_control"}
    (the raw answer lines); raises ConnectionLostError when nothing answers in timeout_s.
    Needs no ur_rtde, so `robolabel devices` can list controllers with it.
    """
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            f = s.makefile("rwb")
            if not f.readline():
                raise OSError("closed before its welcome line")

            def ask(line: str) -> str:
                f.write(line.encode() + b"\n")
                f.flush()
                return f.readline().decode(errors="replace").strip()

            return {
                "host": host,
                "version_text": ask("PolyscopeVersion"),
                "serial": ask("get serial number"),
                "safety": ask("safetystatus"),
                "robot_mode": ask("robotmode"),
                "remote_control": ask("is in remote control"),
            }
    except OSError as e:
        raise ConnectionLostError(
            f"no UR controller answers at {host}:{port} (dashboard server): {e}; "
            "check the address, the network and that the controller is on"
        ) from e


class URArm(Arm):
    """A UR arm driven by ur_rtde: moveL/moveJ with the configured caps, pose and joints
    read back over RTDE, protective stops and lost connections as RobotIOError subclasses.
    """

    Config = URArmConfig

    def __init__(self, config: URArmConfig | None = None, **options: Any) -> None:
        self.config = URArmConfig(**options) if config is None else config
        self.workspace = self.config.workspace
        self._ctrl: Any = None
        self._recv: Any = None
        self.controller_version: tuple[int, ...] | None = None
        self.ik_check_available = False
        self.last_motion_time = 0.0

    def __repr__(self) -> str:
        return f"URArm(host={self.config.host!r})"

    @property
    def host(self) -> str:
        return self.config.host

    # ---- Device ------------------------------------------------------------------------

    def connect(self) -> None:
        """Check the controller, upload ur_rtde's control script, start both interfaces.

        Raises ConnectionLostError (nothing answers), ProtectiveStopError (the arm is
        stopped) or RobotIOError; on failure everything opened so far is closed again.
        """
        if self.is_connected:
            return
        self._teardown()
        try:
            import rtde_control
            import rtde_receive
        except ImportError as e:
            raise RobotIOError(
                f"URArm needs the ur_rtde package (pip install 'robolabel[ur]'): {e}"
            ) from e
        cfg = self.config
        try:
            self._preflight()
            try:
                self._ctrl = rtde_control.RTDEControlInterface(cfg.host, cfg.frequency)
            except RuntimeError as e:
                raise self._connect_error(
                    "starting the control interface (script upload)", e
                ) from e
            try:
                self._recv = rtde_receive.RTDEReceiveInterface(
                    cfg.host, cfg.frequency, RECEIVE_VARIABLES
                )
            except RuntimeError as e:
                raise self._connect_error("starting the receive interface", e) from e
            self._ensure_program_running("connect")
        except BaseException:
            self._teardown()
            raise

    def _connect_error(self, step: str, e: Exception) -> RobotIOError:
        msg = f"connecting to the UR controller at {self.host} failed while {step}: {e}"
        if "connect" in str(e).lower():
            return ConnectionLostError(msg)
        return RobotIOError(msg)

    def disconnect(self) -> None:
        """Stop the control script and close both interfaces; never raises."""
        ctrl = self._ctrl
        if ctrl is not None:
            with contextlib.suppress(Exception):
                if ctrl.isConnected() and ctrl.isProgramRunning():
                    self._call("stopScript", lambda: ctrl.stopScript())
        self._teardown()

    def _teardown(self) -> None:
        """Close both interfaces by releasing them: ur_rtde's destructors call disconnect()
        (which joins the receive thread and closes the sockets, then sleeps 0.5 s; calling
        disconnect() first would pay that sleep twice)."""
        self._ctrl = self._recv = None

    @property
    def is_connected(self) -> bool:
        if self._ctrl is None or self._recv is None:
            return False
        try:
            return bool(self._ctrl.isConnected() and self._recv.isConnected())
        except Exception:
            return False

    # ---- pre-flight (plain sockets, with timeouts) --------------------------------------

    def _preflight(self) -> None:
        """Dashboard: version, safety status, robot mode; RTDE: protocol version answer."""
        host, timeout = self.host, self.config.connect_timeout_s
        info = probe_controller(host, timeout)
        version_text, safety = info["version_text"], info["safety"]
        mode, remote = info["robot_mode"], info["remote_control"]
        self.controller_version = _parse_version(version_text)
        if self.controller_version is None:
            raise RobotIOError(
                f"expected a PolyScope version x.y.z.w from {host}:{DASHBOARD_PORT}, "
                f"got {version_text!r}"
            )
        v = self.controller_version
        self.ik_check_available = (v[0] == 5 and v[1] >= 10) or (v[0] == 3 and v[1] >= 15)
        if "PROTECTIVE_STOP" in safety or "EMERGENCY" in safety or "FAULT" in safety:
            raise ProtectiveStopError(
                f"the UR arm at {host} reports {safety!r}; clear it on the pendant (or "
                "dashboard `unlock protective stop`), then connect again"
            )
        local = host in ("localhost", "127.0.0.1", "::1")
        if not local and v[0] == 5 and v[1] >= 6 and remote.strip().lower() == "false":
            raise RobotIOError(
                f"the UR arm at {host} is in local control; switch it to remote control on "
                "the pendant (PolyScope 5.6+ requires it for scripts sent over the network)"
            )
        if mode.startswith("Robotmode:") and "RUNNING" not in mode:
            raise RobotIOError(
                f"the UR arm at {host} reports {mode!r}; power it on and release the brakes"
            )
        try:
            with socket.create_connection((host, RTDE_PORT), timeout=timeout) as s:
                s.sendall(struct.pack(">HBH", 5, ord("V"), 2))
                head = self._recv_exact(s, 3)
                size, kind = struct.unpack(">HB", head)
                body = self._recv_exact(s, size - 3)
            with socket.create_connection((host, SCRIPT_PORT), timeout=timeout):
                pass
        except OSError as e:
            raise ConnectionLostError(
                f"the UR controller at {host} answers its dashboard but not RTDE "
                f"({RTDE_PORT}) / script ({SCRIPT_PORT}): {e}"
            ) from e
        if kind != ord("V") or not body or body[0] != 1:
            raise RobotIOError(
                f"expected {host}:{RTDE_PORT} to accept RTDE protocol version 2, got "
                f"message type {kind} {body!r}"
            )

    @staticmethod
    def _recv_exact(s: socket.socket, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = s.recv(n - len(buf))
            if not chunk:
                raise OSError("connection closed mid-message")
            buf += chunk
        return buf

    # ---- calls into ur_rtde ----------------------------------------------------------

    def _call(self, what: str, fn: Callable[[], Any], timeout: float | None = None) -> Any:
        """Run one ur_rtde call with a deadline (its methods release the GIL)."""
        timeout = self.config.command_timeout_s if timeout is None else timeout
        box: dict[str, Any] = {}

        def run() -> None:
            try:
                box["value"] = fn()
            except BaseException as e:  # noqa: BLE001 - re-raised in the caller
                box["error"] = e

        th = threading.Thread(target=run, name=f"urarm-{what}", daemon=True)
        th.start()
        th.join(timeout)
        if th.is_alive():
            _STUCK.extend(x for x in (self._ctrl, self._recv) if x is not None)
            self._ctrl = self._recv = None
            raise ConnectionLostError(
                f"{what} on the UR controller at {self.host} got no answer within {timeout} s; "
                "the connection is considered lost"
            )
        if "error" in box:
            e = box["error"]
            if isinstance(e, RobotIOError):
                raise e
            self._raise_state(what, f"ur_rtde raised {type(e).__name__}: {e}")
        return box.get("value")

    def _check_link(self, what: str, moving: bool = False) -> None:
        """RobotIOError when never connected; ConnectionLostError when the link died
        (before `what` was sent, or while it was running when `moving`)."""
        if self._ctrl is None or self._recv is None:
            raise RobotIOError(f"URArm({self.host}) is not connected; call connect() before {what}")
        ctrl_ok = recv_ok = False
        with contextlib.suppress(Exception):
            ctrl_ok = bool(self._ctrl.isConnected())
        with contextlib.suppress(Exception):
            recv_ok = bool(self._recv.isConnected())
        if not (ctrl_ok and recv_ok):
            self._teardown()
            when = (
                f"during {what}; the arm stopped somewhere on its way"
                if moving
                else f"before {what}"
            )
            sent = "" if moving else "; nothing was sent"
            raise ConnectionLostError(
                f"lost the connection to the UR controller at {self.host} {when} "
                f"(control interface {'up' if ctrl_ok else 'down'}, receive interface "
                f"{'up' if recv_ok else 'down'}){sent}. Check the controller, then connect "
                "again (or resume the session)"
            )

    def _check_safety(self, what: str) -> None:
        if self._recv.isProtectiveStopped() or self._recv.isEmergencyStopped():
            kind = "an emergency" if self._recv.isEmergencyStopped() else "a protective"
            raise ProtectiveStopError(
                f"the UR arm at {self.host} is in {kind} stop during {what}; clear it on the "
                "pendant (or dashboard `unlock protective stop`), then resume"
            )

    def _raise_state(self, what: str, detail: str) -> None:
        """Turn a failed call into the most specific error the controller's state explains."""
        self._check_link(what)
        self._check_safety(what)
        if not self._ctrl.isProgramRunning():
            raise RobotIOError(
                f"{what} on the UR controller at {self.host} failed: the control script "
                f"stopped ({detail}); see the controller log (e.g. no IK solution, joint limit)"
            )
        raise RobotIOError(f"{what} on the UR controller at {self.host} failed: {detail}")

    def _ensure_program_running(self, what: str) -> None:
        """Re-upload ur_rtde's control script when it has stopped (after a cleared stop)."""
        self._check_link(what)
        self._check_safety(what)
        if self._ctrl.isProgramRunning():
            return
        self._call("reuploadScript", lambda: self._ctrl.reuploadScript())
        deadline = time.monotonic() + self.config.command_timeout_s
        while not self._ctrl.isProgramRunning():
            self._check_link(what)
            self._check_safety(what)
            if time.monotonic() > deadline:
                raise RobotIOError(
                    f"the control script on the UR controller at {self.host} did not start "
                    f"within {self.config.command_timeout_s} s before {what}; check the pendant"
                )
            time.sleep(0.005)

    # ---- state ---------------------------------------------------------------------------

    def tool_pose(self) -> np.ndarray:
        """(4, 4) T_world_tool from the controller's actual TCP pose."""
        self._check_link("tool_pose")
        return from_xyz_rotvec(self._recv.getActualTCPPose())

    def joints(self) -> np.ndarray:
        """(6,) actual joint angles in radians."""
        self._check_link("joints")
        return np.asarray(self._recv.getActualQ(), dtype=np.float64)

    @property
    def settle_s(self) -> float:
        return self.config.settle_s

    def tool_speed(self) -> float:
        """Linear speed of the TCP in m/s, from the controller's actual_TCP_speed."""
        self._check_link("tool_speed")
        return float(np.linalg.norm(np.asarray(self._recv.getActualTCPSpeed())[:3]))

    @property
    def is_protective_stopped(self) -> bool:
        """Whether the latest RTDE sample reports a protective or emergency stop."""
        self._check_link("is_protective_stopped")
        return bool(self._recv.isProtectiveStopped() or self._recv.isEmergencyStopped())

    # ---- checks --------------------------------------------------------------------------

    @staticmethod
    def _as_pose(T: np.ndarray, what: str) -> np.ndarray:
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise RobotIOError(f"expected a finite (4, 4) {what} pose, got shape {T.shape}")
        return T

    def check_reachable(self, T_world_tool: np.ndarray, what: str = "target") -> None:
        """Raise OutsideWorkspaceError / UnreachableTargetError without moving.

        The workspace box always; when connected (and the controller has
        `get_inverse_kin_has_solution`, PolyScope >= 5.10), the controller's own IK too.
        Not connected: the box only.
        """
        T = self._as_pose(T_world_tool, what)
        self.workspace.check(T, what)
        if self._ctrl is not None and self.config.check_ik and self.ik_check_available:
            self._check_ik(T, what)

    def _check_ik(self, T: np.ndarray, what: str) -> None:
        step = f"the IK check (getInverseKinematicsHasSolution) of {what}"
        self._check_link(step)
        self._ensure_program_running(step)
        pose = to_xyz_rotvec(T).tolist()
        ok = self._call(
            step,
            lambda: self._ctrl.getInverseKinematicsHasSolution(pose),
        )
        if not ok:
            # False also means "the command failed": rule out the link, a stop, the script
            self._check_link(step)
            self._check_safety(step)
            if not self._ctrl.isProgramRunning():
                self._raise_state(step, "no answer from the control script")
            raise UnreachableTargetError(
                f"{what}: the UR controller at {self.host} finds no inverse-kinematics "
                f"solution for the tool at {np.round(T[:3, 3], 4).tolist()} m "
                f"(rotation vector {np.round(pose[3:], 4).tolist()}); nothing was sent"
            )

    def forward_kinematics(self, q: np.ndarray | list[float]) -> np.ndarray:
        """(4, 4) T_world_tool for (6,) joints, computed by the controller (current TCP)."""
        self._check_link("getForwardKinematics")
        self._ensure_program_running("getForwardKinematics")
        q = [float(x) for x in np.asarray(q, dtype=np.float64).reshape(6)]
        tcp = [float(x) for x in self._call("getTCPOffset", lambda: self._ctrl.getTCPOffset())]
        if not any(tcp):
            tcp[5] = 1e-300  # see the module docstring: an all-zero offset is not sent
        pose = self._call("getForwardKinematics", lambda: self._ctrl.getForwardKinematics(q, tcp))
        if not pose or len(pose) != 6:
            self._raise_state("getForwardKinematics", f"got {pose!r}")
        return from_xyz_rotvec(pose)

    # ---- motion ----------------------------------------------------------------------------

    def move_to(self, T_world_tool: np.ndarray) -> float:
        """moveL the tool to a (4, 4) pose at the configured speed; return seconds taken.

        The workspace box is checked before anything is sent, then the controller's IK.
        """
        T = self._as_pose(T_world_tool, "move_to target")
        self.workspace.check(T, "move_to target")
        self._check_link("moveL")
        self._check_safety("moveL")
        if self.config.check_ik and self.ik_check_available:
            self._check_ik(T, "move_to target")
        cfg = self.config
        T0 = self.tool_pose()
        length = max(float(np.linalg.norm(T[:3, 3] - T0[:3, 3])), 0.1 * rotation_angle(T0, T))
        expected = trapezoid_time(length, cfg.speed, cfg.acceleration)
        pose = to_xyz_rotvec(T).tolist()
        return self._run_motion(
            "moveL",
            lambda: self._ctrl.moveL(pose, cfg.speed, cfg.acceleration, True),
            expected,
            lambda: self._arrived_pose(T),
            f"the tool at {np.round(T[:3, 3], 4).tolist()} m",
        )

    def move_joints(self, q: np.ndarray | list[float]) -> float:
        """moveJ to (6,) joint angles at the configured joint speed; return seconds taken.

        The target's tool position (controller forward kinematics) is checked against the
        workspace box first; the joint-space path between is not.
        """
        q_t = np.asarray(q, dtype=np.float64).reshape(6)
        if not np.all(np.isfinite(q_t)):
            raise RobotIOError(f"expected 6 finite joint angles, got {q_t.tolist()}")
        T = self.forward_kinematics(q_t)
        if not self.workspace.contains(T):
            raise OutsideWorkspaceError(
                f"joints {np.round(q_t, 4).tolist()} put the tool at "
                f"{np.round(T[:3, 3], 4).tolist()} m, outside the workspace box "
                f"min={list(self.workspace.min_xyz)} max={list(self.workspace.max_xyz)}; "
                "nothing was sent"
            )
        cfg = self.config
        length = float(np.max(np.abs(q_t - self.joints())))
        expected = trapezoid_time(length, cfg.joint_speed, cfg.joint_acceleration)
        q_list = q_t.tolist()
        return self._run_motion(
            "moveJ",
            lambda: self._ctrl.moveJ(q_list, cfg.joint_speed, cfg.joint_acceleration, True),
            expected,
            lambda: self._arrived_joints(q_t),
            f"joints {np.round(q_t, 4).tolist()}",
        )

    def _arrived_pose(self, T: np.ndarray) -> str | None:
        """None when the reported pose is at T and at rest, else what is missing."""
        A = from_xyz_rotvec(self._recv.getActualTCPPose())
        err = float(np.linalg.norm(A[:3, 3] - T[:3, 3]))
        angle = rotation_angle(A, T)
        if err > self.config.arrival_tolerance_m or angle > self.config.arrival_tolerance_rad:
            return f"{err:.4g} m and {angle:.4g} rad away"
        speed = float(np.linalg.norm(np.asarray(self._recv.getActualTCPSpeed())[:3]))
        return None if speed <= self.config.rest_speed else f"still moving at {speed:.4g} m/s"

    def _arrived_joints(self, q: np.ndarray) -> str | None:
        err = float(np.max(np.abs(np.asarray(self._recv.getActualQ()) - q)))
        if err > self.config.arrival_tolerance_rad:
            return f"{err:.4g} rad away"
        speed = float(np.max(np.abs(np.asarray(self._recv.getActualQd()))))
        return None if speed <= self.config.rest_speed else f"still moving at {speed:.4g} rad/s"

    def _run_motion(
        self,
        what: str,
        send: Callable[[], bool],
        expected_s: float,
        arrived: Callable[[], str | None],
        target: str,
    ) -> float:
        self._ensure_program_running(what)
        op_before = self._ctrl.getAsyncOperationProgressEx().operationId()
        t0 = time.monotonic()
        if not self._call(what, send):
            self._raise_state(what, f"the controller refused {what} to {target}")
        deadline = t0 + 2.0 * expected_s + self.config.motion_margin_s
        last_ts, last_change = None, time.monotonic()
        while True:
            self._check_link(what, moving=True)
            self._check_safety(what)
            status = self._ctrl.getAsyncOperationProgressEx()
            if status.operationId() != op_before and not status.isAsyncOperationRunning():
                break
            if not self._ctrl.isProgramRunning():
                self._raise_state(what, f"while moving to {target}")
            now = time.monotonic()
            ts = self._recv.getTimestamp()
            if ts != last_ts:
                last_ts, last_change = ts, now
            elif now - last_change > self.config.data_timeout_s:
                self._teardown()
                raise ConnectionLostError(
                    f"the UR controller at {self.host} sent no RTDE data for "
                    f"{self.config.data_timeout_s} s during {what} to {target}"
                )
            if now > deadline:
                with contextlib.suppress(Exception):
                    self._call("stopL", lambda: self._ctrl.stopL(2.0, False))
                raise RobotIOError(
                    f"{what} to {target} on the UR controller at {self.host} did not finish "
                    f"within {deadline - t0:.1f} s (expected {expected_s:.2f} s); stopped"
                )
            time.sleep(0.002)
        # The receive interface may lag the control interface that saw "done" (by many
        # samples on a busy host): wait for a sample at the target and at rest, for up to
        # half a second of the controller's own time (a busy host only waits longer).
        ts_done = self._recv.getTimestamp()
        last_ts, last_change = ts_done, time.monotonic()
        while (err := arrived()) is not None:
            ts = self._recv.getTimestamp()
            if ts >= ts_done + 0.5:
                break  # the controller's time says it stays where it is
            now = time.monotonic()
            if ts != last_ts:
                last_ts, last_change = ts, now
            elif now - last_change > self.config.data_timeout_s:
                break  # no samples: _check_link below names the lost connection
            time.sleep(0.002)
        if err is not None:
            self._check_link(what)
            self._check_safety(what)
            raise RobotIOError(
                f"{what} on the UR controller at {self.host} did not come to rest at {target}: "
                f"{err}"
            )
        self.last_motion_time = time.monotonic() - t0
        return self.last_motion_time
