"""A protocol-level UR controller simulator that the real `ur_rtde` client can drive.

It listens where a UR e-Series controller does, on 127.0.0.1 by default:

- 30004 RTDE: protocol version 2 handshake (V, v, O, I, S, P) and `U` data packages
  streamed at the rate the client asks for (capped at `frequency`), from a thread per
  connection that never waits on the arm;
- 29999 dashboard: a welcome line, then one answer line per command line
  (`PolyscopeVersion`, `get serial number`, `robotmode`, `safetystatus`,
  `unlock protective stop`, `stop`, `play`, ...), plus `sim ...` commands that only this
  simulator knows (fault injection and inspection for tests in another process);
- 30003 script: whatever is uploaded is read and discarded; a complete script counts as
  ur_rtde's control script being started.

Behind the ports is a simulated UR5e (`robot_io.sim.kinematics.UR5eKinematics` unless
another kinematics object with `fk(q) -> (4, 4)` and `ik_nearest(T, q_ref) -> (6,)` is
given) and an emulation of ur_rtde's control script: it reads `input_int_register_0`
(command id) with the arguments in `input_double_register_0..13` and
`input_int_register_1`, answers through `output_int_register_0` (1 ready, 2 done),
`output_int_register_1`, `output_double_register_0..5` and the async-progress register
`output_int_register_2`, and reports `runtime_state` 2 while it runs. moveJ and moveL run
over time with the commanded speed and acceleration (trapezoidal profile; `time_scale`
shrinks the durations for tests), along a joint-space or a straight tool path.

Observed limits of ur_rtde 1.6.5 that shape this module: the client always uses ports
30004/29999/30003 (other ports only serve raw-protocol tests), and its Python
constructors keep the GIL while they wait for the handshake, so the real client and this
simulator must live in different processes: use `URControllerProcess` (or
`robolabel sim controller`) for that; `URControllerSim` is the in-process server itself.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robot_io.errors import RobotIOError, UnreachableTargetError
from robot_io.poses import from_xyz_rotvec, rotation_angle, to_xyz_rotvec

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003

CONTROLLER_VERSION = (5, 11, 1, 108318)  # PolyScope 5.11: minor >= 4 keeps ur_rtde happy
SERIAL_NUMBER = "20235500001"
MAX_LOG = 10000  # commands and errors kept for inspection

# RTDE message types (ASCII letters).
RTDE_REQUEST_PROTOCOL_VERSION = 86  # V
RTDE_GET_URCONTROL_VERSION = 118  # v
RTDE_TEXT_MESSAGE = 77  # M
RTDE_DATA_PACKAGE = 85  # U
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = 79  # O
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = 73  # I
RTDE_CONTROL_PACKAGE_START = 83  # S
RTDE_CONTROL_PACKAGE_PAUSE = 80  # P

# runtime_state, robot_mode, safety_mode values and status bits.
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2
ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = 3, 5, 7
SAFETY_MODE_NORMAL, SAFETY_MODE_PROTECTIVE_STOP = 1, 3
SAFETY_BIT_NORMAL, SAFETY_BIT_PROTECTIVE_STOPPED, SAFETY_BIT_EMERGENCY_STOPPED = 0, 2, 7
ROBOT_BIT_POWER_ON, ROBOT_BIT_PROGRAM_RUNNING = 0, 1

# Control-script command ids (ur_rtde's RobotCommand::Type).
CMD_NAMES = {
    1: "moveJ",
    2: "moveJ_IK",
    3: "moveL",
    4: "moveL_FK",
    29: "setTcp",
    30: "getInverseKinematics",
    31: "triggerProtectiveStop",
    33: "stopL",
    34: "stopJ",
    36: "isPoseWithinSafetyLimits",
    37: "isJointsWithinSafetyLimits",
    40: "getTCPOffset",
    43: "getForwardKinematics",
    44: "getForwardKinematics",
    46: "getInverseKinematics",
    47: "isSteady",
    58: "getActualToolFlangePose",
    60: "getInverseKinematicsHasSolution",
    61: "getInverseKinematicsHasSolution",
    255: "stopScript",
}
# Commands the real script answers every cycle without the ready/done handshake.
REALTIME_CMDS = {6, 9, 10, 11, 24, 25, 26, 27, 38, 58}

# RTDE type name -> struct format (big-endian, no padding).
TYPE_FORMATS = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}
_VECTOR3D_OUTPUTS = {"actual_tool_accelerometer", "payload_cog", "elbow_position", "elbow_velocity"}
_DOUBLE_OUTPUTS = {
    "timestamp",
    "actual_execution_time",
    "speed_scaling",
    "target_speed_fraction",
    "actual_momentum",
    "actual_main_voltage",
    "actual_robot_voltage",
    "actual_robot_current",
    "standard_analog_input0",
    "standard_analog_input1",
    "standard_analog_output0",
    "standard_analog_output1",
    "payload",
    "tool_analog_input0",
    "tool_analog_input1",
    "tool_output_current",
    "tool_temperature",
    "io_current",
    "actual_robot_energy_consumed",
    "actual_robot_braking_energy_dissipated",
}
_INT32_OUTPUTS = {"robot_mode", "safety_mode", "safety_status", "tool_mode", "tool_output_voltage"}
_UINT32_OUTPUTS = {
    "runtime_state",
    "robot_status_bits",
    "safety_status_bits",
    "analog_io_types",
    "output_bit_registers0_to_31",
    "output_bit_registers32_to_63",
    "tool_analog_input_types",
    "euromap67_input_bits",
    "euromap67_output_bits",
}
_UINT64_OUTPUTS = {"actual_digital_input_bits", "actual_digital_output_bits"}
_UINT8_INPUTS = {
    "standard_digital_output_mask",
    "standard_digital_output",
    "configurable_digital_output_mask",
    "configurable_digital_output",
    "tool_digital_output_mask",
    "tool_digital_output",
    "standard_analog_output_mask",
    "standard_analog_output_type",
}


def output_type(name: str) -> str:
    """RTDE type of an output field, as ur_rtde decodes it (unknown names: VECTOR6D)."""
    if re.fullmatch(r"output_int_register_\d+", name):
        return "INT32"
    if re.fullmatch(r"output_double_register_\d+", name):
        return "DOUBLE"
    if re.fullmatch(r"output_bit_register_\d+", name):
        return "BOOL"
    if name == "joint_mode":
        return "VECTOR6INT32"
    for names, kind in (
        (_VECTOR3D_OUTPUTS, "VECTOR3D"),
        (_DOUBLE_OUTPUTS, "DOUBLE"),
        (_INT32_OUTPUTS, "INT32"),
        (_UINT32_OUTPUTS, "UINT32"),
        (_UINT64_OUTPUTS, "UINT64"),
    ):
        if name in names:
            return kind
    return "VECTOR6D"  # target_q, actual_TCP_pose, joint_temperatures, payload_inertia, ...


def input_type(name: str) -> str:
    """RTDE type of an input field."""
    if re.fullmatch(r"input_int_register_\d+", name):
        return "INT32"
    if re.fullmatch(r"input_double_register_\d+", name) or name in (
        "standard_analog_output_0",
        "standard_analog_output_1",
        "speed_slider_fraction",
    ):
        return "DOUBLE"
    if re.fullmatch(r"input_bit_register_\d+", name):
        return "BOOL"
    if name in _UINT8_INPUTS:
        return "UINT8"
    if name in ("speed_slider_mask", "input_bit_registers0_to_31", "input_bit_registers32_to_63"):
        return "UINT32"
    if name == "external_force_torque":
        return "VECTOR6D"
    return "DOUBLE"


def trapezoid_duration(length: float, v: float, a: float) -> float:
    """Seconds to travel `length` from rest to rest with speed cap v and acceleration a."""
    if length <= 0.0:
        return 0.0
    v, a = max(v, 1e-9), max(a, 1e-9)
    if length < v * v / a:  # never reaches v: triangular profile
        return 2.0 * math.sqrt(length / a)
    return length / v + v / a


def trapezoid_fraction(t: float, length: float, v: float, a: float) -> float:
    """Fraction of `length` covered after t seconds of a rest-to-rest trapezoidal motion."""
    total = trapezoid_duration(length, v, a)
    if length <= 0.0 or t >= total:
        return 1.0
    if t <= 0.0:
        return 0.0
    v, a = max(v, 1e-9), max(a, 1e-9)
    if length < v * v / a:
        t_acc, v_peak = total / 2.0, math.sqrt(length * a)
    else:
        t_acc, v_peak = v / a, v
    if t < t_acc:
        s = 0.5 * a * t * t
    elif t < total - t_acc:
        s = 0.5 * a * t_acc * t_acc + v_peak * (t - t_acc)
    else:
        r = total - t
        s = length - 0.5 * a * r * r
    return min(max(s / length, 0.0), 1.0)


@dataclass
class _Motion:
    """A planned motion: joint samples along a path parameter, and its speed profile."""

    kind: str  # "moveJ" | "moveL"
    q_samples: np.ndarray  # (K, 6) joints at evenly spaced path fractions 0..1
    length: float  # path length in the units of v, a
    v: float
    a: float
    t0: float
    duration: float  # seconds, already scaled by time_scale
    time_scale: float
    asynchronous: bool

    def joints_at(self, now: float) -> tuple[np.ndarray, bool]:
        """(6,) joints at time `now` and whether the motion is over."""
        if self.duration <= 0.0 or now >= self.t0 + self.duration:
            return self.q_samples[-1].copy(), True
        t = (now - self.t0) / self.time_scale if self.time_scale > 0 else math.inf
        s = trapezoid_fraction(t, self.length, self.v, self.a)
        x = s * (len(self.q_samples) - 1)
        i = min(int(x), len(self.q_samples) - 2)
        w = x - i
        return (1.0 - w) * self.q_samples[i] + w * self.q_samples[i + 1], False


@dataclass
class _PlanJob:
    """A move command waiting to be planned: command id, start joints, target, caps."""

    cmd: int
    q0: np.ndarray
    target: np.ndarray
    v: float
    a: float
    asynchronous: bool


@dataclass
class _OutputRecipe:
    names: list[str]
    fmt: struct.Struct
    frequency: float


@dataclass
class _RTDESession:
    outputs: _OutputRecipe | None = None
    inputs: dict[int, tuple[list[str], list[str]]] = field(default_factory=dict)
    started: bool = False


def _pack(msg_type: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", len(payload) + 3, msg_type) + payload


class URControllerSim:
    """The simulated controller in this process: three servers and a control-script loop.

    sim = URControllerSim(); sim.start() ... sim.stop() (or `with URControllerSim() as sim:`).
    Ports other than 30004/29999/30003 are accepted for raw-protocol tests only: ur_rtde
    1.6.5 cannot be told to use them. `time_scale` multiplies every motion's duration
    (1.0 real time, 0.0 instantaneous). Fault hooks: `protective_stop()`,
    `clear_protective_stop()`, and `stop()` mid-session (every socket closes at once).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        frequency: float = 500.0,
        kinematics: Any = None,
        *,
        rtde_port: int = RTDE_PORT,
        dashboard_port: int = DASHBOARD_PORT,
        script_port: int = SCRIPT_PORT,
        time_scale: float = 1.0,
        q_home: np.ndarray | list[float] | None = None,
        version: tuple[int, int, int, int] = CONTROLLER_VERSION,
    ):
        if frequency <= 0:
            raise RobotIOError(f"expected a positive RTDE frequency in Hz, got {frequency}")
        if time_scale < 0:
            raise RobotIOError(f"expected time_scale >= 0, got {time_scale}")
        if kinematics is None:
            from robot_io.sim.kinematics import UR5eKinematics

            kinematics = UR5eKinematics()
        self.host = host
        self.frequency = float(frequency)
        self.kinematics = kinematics
        self.ports = {"rtde": rtde_port, "dashboard": dashboard_port, "script": script_port}
        self.time_scale = float(time_scale)
        self.version = tuple(int(x) for x in version)
        self._lock = threading.RLock()
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: list[socket.socket] = []
        self._conns: set[socket.socket] = set()
        self._started_at = time.monotonic()
        self._running = False
        # robot and script state (guarded by _lock)
        q0 = self._default_home() if q_home is None else np.asarray(q_home, dtype=np.float64)
        self._q = np.array(q0, dtype=np.float64).reshape(6)
        self._qd = np.zeros(6)
        self._tcp_offset = np.zeros(6)
        self._pose_vec = np.zeros(6)
        self._update_pose()
        self._in_int = [0] * 48
        self._in_double = [0.0] * 48
        self._out_int = [0] * 48
        self._out_double = [0.0] * 48
        self._runtime_state = RUNTIME_STOPPED
        self._robot_mode = ROBOT_MODE_RUNNING
        self._protective_stop = False
        self._executing = False
        self._motion: _Motion | None = None
        self._plan_job: _PlanJob | None = None
        self._blocking = False
        self._async_op_id = 0
        self._async_wr_count = 0
        self._last_script: str | None = None
        self._stop_reason = ""
        self.scripts_received = 0
        self.commands: list[dict[str, Any]] = []
        self.errors: list[str] = []
        self.unknown_outputs: set[str] = set()

    # ----------------------------------------------------------------- lifecycle

    def _default_home(self) -> np.ndarray:
        home = getattr(self.kinematics, "q_home", None)
        if home is None:
            with contextlib.suppress(ImportError, AttributeError):
                from robot_io.sim import arm as sim_arm

                home = getattr(sim_arm, "DEFAULT_HOME_JOINTS", None)
        if home is None:
            home = [0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0]
        return np.asarray(home, dtype=np.float64)

    def start(self) -> URControllerSim:
        """Bind the three ports and start the threads; RobotIOError if a port is taken."""
        if self._running:
            return self
        self._stopping.clear()
        try:
            for name, handler in (
                ("dashboard", self._serve_dashboard),
                ("script", self._serve_script),
                ("rtde", self._serve_rtde),
            ):
                srv = self._listen(name)
                self._spawn(f"ur-sim-{name}-accept", self._accept_loop, srv, handler)
        except BaseException:
            self.stop()
            raise
        self._running = True
        self._spawn("ur-sim-controller", self._controller_loop)
        return self

    def _listen(self, name: str) -> socket.socket:
        port = self.ports[name]
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            srv.bind((self.host, port))
        except OSError as e:
            srv.close()
            raise RobotIOError(
                f"simulated UR controller cannot listen on {self.host}:{port} ({name}): {e}; "
                "is another controller (simulated or real) already running there?"
            ) from e
        srv.listen(8)
        srv.settimeout(0.1)
        self.ports[name] = srv.getsockname()[1]  # port 0 = any free port (raw-protocol tests)
        self._listeners.append(srv)
        return srv

    def _spawn(self, name: str, target, *args) -> None:
        th = threading.Thread(target=target, args=args, name=name, daemon=True)
        th.start()
        with self._lock:
            self._threads = [t for t in self._threads if t.is_alive()] + [th]

    def stop(self) -> None:
        """Close every listening and connected socket and join the threads."""
        self._stopping.set()
        for s in self._listeners:
            with contextlib.suppress(OSError):
                s.close()
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                c.close()
        current = threading.current_thread()
        with self._lock:
            threads = list(self._threads)
        for th in threads:
            if th is not current:
                th.join(timeout=5.0)
        self._threads = [th for th in self._threads if th.is_alive()]
        self._listeners.clear()
        self._running = False

    @property
    def is_running(self) -> bool:
        return self._running and not self._stopping.is_set()

    def serve_forever(self) -> None:
        """start(), then block until stop() or Ctrl-C/SIGTERM, then stop()."""
        self.start()
        try:
            while not self._stopping.wait(0.2):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def __enter__(self) -> URControllerSim:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ----------------------------------------------------------- state and hooks

    def _now(self) -> float:
        return time.monotonic()

    def _update_pose(self) -> None:
        T = np.asarray(self.kinematics.fk(self._q), dtype=np.float64)
        if np.any(self._tcp_offset):
            T = T @ from_xyz_rotvec(self._tcp_offset)
        self._pose_vec = to_xyz_rotvec(T)

    def joints(self) -> np.ndarray:
        """(6,) current joint angles in radians."""
        with self._lock:
            return self._q.copy()

    def tool_pose(self) -> np.ndarray:
        """(4, 4) current T_world_tool (the pose streamed as actual_TCP_pose)."""
        with self._lock:
            return from_xyz_rotvec(self._pose_vec)

    def set_joints(self, q: np.ndarray | list[float]) -> None:
        """Teleport the arm (no motion, no command); for test set-up."""
        with self._lock:
            if self._blocking:  # a synchronous move in progress ends here
                self._out_int[0] = 2
            self._halt_motion()
            self._q = np.asarray(q, dtype=np.float64).reshape(6).copy()
            self._qd[:] = 0.0
            self._update_pose()

    def protective_stop(self) -> None:
        """Stop the arm where it is as a protective stop would: safety_status_bits bit 2,
        safety_mode 3, control script stopped (ur_rtde must re-upload it once cleared)."""
        with self._lock:
            self._halt_motion()
            self._protective_stop = True
            self._stop_program("protective stop")

    def clear_protective_stop(self) -> None:
        """What `unlock protective stop` on the dashboard does; the script stays stopped."""
        with self._lock:
            self._protective_stop = False

    @property
    def is_protective_stopped(self) -> bool:
        return self._protective_stop

    @property
    def runtime_state(self) -> int:
        return self._runtime_state

    def state(self) -> dict[str, Any]:
        """A JSON-friendly snapshot: joints, TCP pose vector, modes, registers in use."""
        with self._lock:
            return {
                "pid": os.getpid(),
                "q": self._q.tolist(),
                "tcp_pose": self._pose_vec.tolist(),
                "runtime_state": self._runtime_state,
                "robot_mode": self._robot_mode,
                "protective_stop": self._protective_stop,
                "moving": self._motion is not None,
                "scripts_received": self.scripts_received,
                "commands": len(self.commands),
                "errors": list(self.errors),
                "stop_reason": self._stop_reason,
            }

    def _halt_motion(self) -> None:
        self._plan_job = None
        if self._motion is not None:
            self._q, _ = self._motion.joints_at(self._now())
            self._motion = None
            self._qd[:] = 0.0
            self._update_pose()
        self._blocking = False

    def _stop_program(self, why: str) -> None:
        self._plan_job = None
        if self._runtime_state == RUNTIME_PLAYING and self._motion is not None:
            self._halt_motion()
        if self._runtime_state == RUNTIME_PLAYING:
            self._signal_async(-1)
        self._runtime_state = RUNTIME_STOPPED
        self._executing = False
        self._blocking = False
        self._stop_reason = why

    def _start_program(self, text: str) -> bool:
        self._last_script = text
        if self._protective_stop or self._robot_mode != ROBOT_MODE_RUNNING:
            self.errors.append(
                "script not started: "
                + ("protective stop active" if self._protective_stop else "robot not running")
            )
            return False
        self._halt_motion()
        self._runtime_state = RUNTIME_PLAYING
        self._executing = False
        self._signal_async(-1)  # reset_async_progress()
        self._out_int[0] = 1  # signal_ready()
        return True

    # --------------------------------------------------------- control script

    def _signal_async(self, value: int) -> None:
        """ur_rtde's write_async_progress_register: op id, write count, running bit."""
        self._async_wr_count = (self._async_wr_count + 1) % 128
        if value == 0:
            self._async_op_id = (self._async_op_id + 1) % 128
        reg = self._async_wr_count * 65536 + self._async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self._out_int[2] = reg

    def _controller_loop(self) -> None:
        period = 1.0 / self.frequency
        next_t = self._now()
        while not self._stopping.is_set():
            with self._lock:
                self._step(self._now())
                job = self._plan_job
            if job is not None:
                self._run_plan(job)  # IK along the path, without holding up the streams
            next_t += period
            delay = next_t - self._now()
            if delay < -10 * period:
                next_t = self._now()
            elif delay > 0:
                self._stopping.wait(delay)

    def _step(self, now: float) -> None:
        if self._motion is not None:
            q_prev = self._q
            self._q, done = self._motion.joints_at(now)
            self._qd = (self._q - q_prev) * self.frequency
            self._update_pose()
            if done:
                motion, self._motion = self._motion, None
                self._qd[:] = 0.0
                if motion.asynchronous:
                    self._signal_async(-1)
                elif self._blocking:
                    self._blocking = False
                    self._out_int[0] = 2  # signal_done_with_cmd()
        if self._runtime_state != RUNTIME_PLAYING or self._blocking:
            return
        cmd = self._in_int[0]
        if cmd in REALTIME_CMDS:
            self._process(cmd)
            self._out_int[0] = 1
        elif cmd == 0:
            self._executing = False
            self._out_int[0] = 1
        elif not self._executing:
            self._executing = True
            self._process(cmd)

    def _args(self, n: int, start: int = 0) -> np.ndarray:
        return np.array(self._in_double[start : start + n], dtype=np.float64)

    def _process(self, cmd: int) -> None:
        name = CMD_NAMES.get(cmd, f"cmd{cmd}")
        if cmd not in REALTIME_CMDS:  # servo/speed streams would flood the log
            self.commands.append(
                {"id": cmd, "name": name, "doubles": self._in_double[:14], "int1": self._in_int[1]}
            )
            del self.commands[:-MAX_LOG]
        try:
            done = self._execute(cmd)
        except (UnreachableTargetError, RobotIOError, ValueError) as e:
            # URScript raises a runtime error and the program stops (as on the real arm)
            self.errors.append(f"{name}: {e}")
            del self.errors[:-MAX_LOG]
            self._stop_program(f"{name}: {e}")
            return
        if cmd == 255:
            return
        if done:
            self._out_int[0] = 2

    def _execute(self, cmd: int) -> bool:
        """Run one command; False when the done signal comes later (a blocking motion)."""
        if cmd in (1, 2, 3, 4):
            asynchronous = self._in_int[1] == 1
            target = self._args(6)
            v, a = self._in_double[6], self._in_double[7]
            self._stop_async_move()
            # planned by the controller loop outside the lock; the script is busy meanwhile
            self._plan_job = _PlanJob(cmd, self._q.copy(), target, v, a, asynchronous)
            self._blocking = True
            return False
        if cmd in (33, 34):  # stopL / stopJ: stop now (deceleration not simulated)
            self._stop_async_move()
            return True
        if cmd == 29:
            self._tcp_offset = self._args(6)
            self._update_pose()
            return True
        if cmd == 40:
            self._out_double[:6] = self._tcp_offset.tolist()
            return True
        if cmd in (30, 46):
            x = from_xyz_rotvec(self._args(6))
            q_ref = self._args(6, 6) if cmd == 30 else self._q
            self._out_double[:6] = self._ik(x, q_ref).tolist()
            return True
        if cmd in (60, 61):
            x = from_xyz_rotvec(self._args(6))
            q_ref = self._args(6, 6) if cmd == 61 else self._q
            self._out_int[1] = int(self._has_ik(x, q_ref))
            return True
        if cmd == 36:
            self._out_int[1] = int(self._has_ik(from_xyz_rotvec(self._args(6)), self._q))
            return True
        if cmd == 37:
            q = self._args(6)
            self._out_int[1] = int(bool(np.all(np.abs(q) <= 2 * math.pi + 1e-9)))
            return True
        if cmd in (43, 44):
            q = self._args(6) if cmd == 44 else self._q
            T = self._fk(q)
            if cmd == 44 and np.any(self._args(6, 6)):
                T = T @ from_xyz_rotvec(self._args(6, 6))
            self._out_double[:6] = to_xyz_rotvec(T).tolist()
            return True
        if cmd == 58:
            self._out_double[:6] = to_xyz_rotvec(self._fk(self._q)).tolist()
            return True
        if cmd == 47:
            self._out_int[1] = int(self._motion is None)
            return True
        if cmd == 31:
            self.protective_stop()
            return False
        if cmd == 255:
            self._stop_program("stopScript")
            return False
        return True  # anything else: accepted and ignored, like a no-op

    def _stop_async_move(self) -> None:
        if self._motion is not None:
            self._halt_motion()
            self._signal_async(-1)

    def _fk(self, q: np.ndarray) -> np.ndarray:
        T = np.asarray(self.kinematics.fk(np.asarray(q, dtype=np.float64)), dtype=np.float64)
        return T @ from_xyz_rotvec(self._tcp_offset) if np.any(self._tcp_offset) else T

    def _flange(self, T_tool: np.ndarray) -> np.ndarray:
        if not np.any(self._tcp_offset):
            return T_tool
        return T_tool @ np.linalg.inv(from_xyz_rotvec(self._tcp_offset))

    def _ik(self, T_tool: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
        try:
            q = self.kinematics.ik_nearest(self._flange(T_tool), np.asarray(q_ref))
        except RobotIOError:
            raise
        except Exception as e:  # a kinematics that reports failure another way
            raise UnreachableTargetError(f"no inverse kinematics solution: {e}") from e
        return np.asarray(q, dtype=np.float64).reshape(6)

    def _has_ik(self, T_tool: np.ndarray, q_ref: np.ndarray) -> bool:
        try:
            self._ik(T_tool, q_ref)
        except RobotIOError:
            return False
        return True

    def _run_plan(self, job: _PlanJob) -> None:
        """Plan a queued move (no lock held), then start it, unless it was cancelled."""
        name = CMD_NAMES[job.cmd]
        try:
            if job.cmd in (1, 2):
                q1 = job.target if job.cmd == 1 else self._ik(from_xyz_rotvec(job.target), job.q0)
                kind, q_samples = "moveJ", np.stack([job.q0, q1])
                length = float(np.max(np.abs(q1 - job.q0)))  # leading axis, rad
            else:
                T1 = from_xyz_rotvec(job.target) if job.cmd == 3 else self._fk(job.target)
                kind = "moveL"
                q_samples, length = self._plan_line(job.q0, T1)
            error = None
        except (RobotIOError, ValueError) as e:
            error = e
        with self._lock:
            if self._plan_job is not job:
                return  # stopped, protective-stopped or replaced meanwhile
            self._plan_job = None
            if error is not None:
                # URScript raises a runtime error and the program stops (as on the real arm)
                self.errors.append(f"{name}: {error}")
                del self.errors[:-MAX_LOG]
                self._stop_program(f"{name}: {error}")
                return
            duration = trapezoid_duration(length, job.v, job.a) * self.time_scale
            self._motion = _Motion(
                kind,
                q_samples,
                length,
                job.v,
                job.a,
                self._now(),
                duration,
                self.time_scale,
                job.asynchronous,
            )
            if job.asynchronous:
                self._signal_async(0)
                self._blocking = False
                self._out_int[0] = 2  # done: the move runs on in the background

    def _plan_line(self, q0: np.ndarray, T1: np.ndarray) -> tuple[np.ndarray, float]:
        """(K, 6) joints along the straight tool path from fk(q0) to T1, and its length."""
        T0 = self._fk(q0)
        d = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        angle = rotation_angle(T0, T1)
        # rotation counts as the travel of a point 0.1 m from the TCP
        length = max(d, 0.1 * angle)
        n = int(min(max(math.ceil(length / 0.005), 1), 200)) + 1
        from scipy.spatial.transform import Rotation, Slerp

        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
        samples = [q0]
        for s in np.linspace(0.0, 1.0, n)[1:]:
            T = np.eye(4)
            T[:3, :3] = slerp([s]).as_matrix()[0]
            T[:3, 3] = (1.0 - s) * T0[:3, 3] + s * T1[:3, 3]
            if s == 1.0:
                T = T1
            samples.append(self._ik(T, samples[-1]))
        q_samples = np.stack(samples)
        jump = np.max(np.abs(np.diff(q_samples, axis=0)))
        if jump > 0.5:  # the straight line crosses a singularity or a wrist flip
            p = np.round(T1[:3, 3], 4).tolist()
            raise UnreachableTargetError(
                f"moveL to {p}: the linear path needs a {jump:.2f} rad joint jump between "
                "waypoints (singularity); use moveJ"
            )
        return q_samples, length

    # ---------------------------------------------------------------- servers

    def _accept_loop(self, srv: socket.socket, handler) -> None:
        while not self._stopping.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(5.0)
            with self._lock:
                if self._stopping.is_set():
                    conn.close()
                    return
                self._conns.add(conn)
            self._spawn(f"{threading.current_thread().name}-conn", self._run_conn, conn, handler)

    def _run_conn(self, conn: socket.socket, handler) -> None:
        try:
            handler(conn)
        except OSError:
            pass
        finally:
            with self._lock:
                self._conns.discard(conn)
            with contextlib.suppress(OSError):
                conn.close()

    # dashboard ---------------------------------------------------------------

    def _serve_dashboard(self, conn: socket.socket) -> None:
        conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
        buf = b""
        while not self._stopping.is_set():
            r, _, _ = select.select([conn], [], [], 0.1)
            if not r:
                continue
            data = conn.recv(4096)
            if not data:
                return
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                reply = self.dashboard_command(line.decode("utf-8", "replace").strip())
                conn.sendall(reply.encode() + b"\n")
                if reply == "Disconnected":
                    return

    def dashboard_command(self, line: str) -> str:
        """The answer line of the dashboard server to one command line."""
        cmd = line.strip()
        low = cmd.lower()
        major, minor, bugfix, build = self.version
        with self._lock:
            running = self._runtime_state == RUNTIME_PLAYING
            if low == "polyscopeversion":
                return f"URSoftware {major}.{minor}.{bugfix}.{build} (robolabel simulator)"
            if low == "version":
                return f"{major}.{minor}.{bugfix}.{build}"
            if low == "get serial number":
                return SERIAL_NUMBER
            if low == "get robot model":
                return "UR5"
            if low == "is in remote control":
                return "true"
            if low == "robotmode":
                names = {3: "POWER_OFF", 5: "IDLE", 7: "RUNNING"}
                return f"Robotmode: {names.get(self._robot_mode, 'RUNNING')}"
            if low in ("safetystatus", "safetymode"):
                state = "PROTECTIVE_STOP" if self._protective_stop else "NORMAL"
                return f"{'Safetystatus' if low == 'safetystatus' else 'Safetymode'}: {state}"
            if low == "unlock protective stop":
                self._protective_stop = False
                return "Protective stop releasing"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "close popup":
                return "closing popup"
            if low == "running":
                return f"Program running: {'true' if running else 'false'}"
            if low == "programstate":
                return "PLAYING rtde_control" if running else "STOPPED <unnamed>"
            if low == "get loaded program":
                return "No program loaded"
            if low == "stop":
                self._stop_program("dashboard stop")
                return "Stopped"
            if low == "pause":
                return "Pausing program"
            if low == "play":
                if self._last_script is not None and self._start_program(self._last_script):
                    return "Starting program"
                return "Failed to execute: play"
            if low == "power on":
                self._robot_mode = ROBOT_MODE_IDLE
                return "Powering on"
            if low == "power off":
                self._stop_program("power off")
                self._robot_mode = ROBOT_MODE_POWER_OFF
                return "Powering off"
            if low == "brake release":
                self._robot_mode = ROBOT_MODE_RUNNING
                return "Brake releasing"
            if low == "quit":
                return "Disconnected"
            if low.startswith("sim "):
                return self._sim_command(low[4:].strip())
        return f"could not understand: '{cmd}'"

    def _sim_command(self, cmd: str) -> str:
        """Simulator-only dashboard commands (not on a real controller)."""
        if cmd == "protective stop":
            self.protective_stop()
            return "Protective stop triggered"
        if cmd == "clear protective stop":
            self.clear_protective_stop()
            return "Protective stop cleared"
        if cmd == "state":
            return json.dumps(self.state())
        if cmd == "commands":
            return json.dumps(self.commands)
        if cmd == "clear commands":
            self.commands.clear()
            self.errors.clear()
            return "Commands cleared"
        if cmd.startswith("set joints "):
            self.set_joints(json.loads(cmd[len("set joints ") :]))
            return "Joints set"
        if cmd == "shutdown":
            threading.Thread(target=self.stop, daemon=True).start()
            return "Shutting down"
        return f"could not understand: 'sim {cmd}'"

    # script --------------------------------------------------------------------

    def _serve_script(self, conn: socket.socket) -> None:
        buf = bytearray()
        last_data = 0.0
        while not self._stopping.is_set():
            r, _, _ = select.select([conn], [], [], 0.02)
            if r:
                data = conn.recv(65536)
                if not data:
                    break
                buf += data
                last_data = self._now()
                if not self._script_complete(buf):
                    continue
            elif not buf or self._now() - last_data < 0.05:
                continue
            self._on_script(bytes(buf))
            buf.clear()
        if buf:
            self._on_script(bytes(buf))

    @staticmethod
    def _script_complete(buf: bytearray) -> bool:
        text = bytes(buf).rstrip()
        return text.startswith(b"def ") and (text.endswith(b"\nend") or text == b"end")

    def _on_script(self, data: bytes) -> None:
        text = data.decode("utf-8", "replace")
        with self._lock:
            self.scripts_received += 1
            self._start_program(text)

    # RTDE ----------------------------------------------------------------------

    def _serve_rtde(self, conn: socket.socket) -> None:
        sess = _RTDESession()
        buf = bytearray()
        next_tick = 0.0
        while not self._stopping.is_set():
            now = self._now()
            if sess.started and sess.outputs is not None:
                timeout = max(0.0, next_tick - now)
            else:
                timeout = 0.1
            r, _, _ = select.select([conn], [], [], timeout)
            if r:
                data = conn.recv(65536)
                if not data:
                    return
                buf += data
                while len(buf) >= 3:
                    size, mtype = struct.unpack_from(">HB", buf)
                    if size < 3:
                        return  # garbage: drop the connection as the controller would
                    if len(buf) < size:
                        break
                    payload = bytes(buf[3:size])
                    del buf[:size]
                    was_started = sess.started
                    self._rtde_message(conn, sess, mtype, payload)
                    if sess.started and not was_started:
                        next_tick = self._now()
            if sess.started and sess.outputs is not None:
                now = self._now()
                if now >= next_tick:
                    conn.sendall(self._data_package(sess.outputs))
                    period = 1.0 / sess.outputs.frequency
                    next_tick += period
                    if next_tick < now - 5 * period:  # fell behind: skip, never burst
                        next_tick = now + period

    def _rtde_message(self, conn: socket.socket, sess: _RTDESession, mtype: int, payload: bytes):
        if mtype == RTDE_REQUEST_PROTOCOL_VERSION:
            conn.sendall(_pack(mtype, b"\x01"))
        elif mtype == RTDE_GET_URCONTROL_VERSION:
            conn.sendall(_pack(mtype, struct.pack(">IIII", *self.version)))
        elif mtype == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            (freq,) = struct.unpack_from(">d", payload)
            names = [n for n in payload[8:].decode("utf-8", "replace").split(",") if n]
            types = [output_type(n) for n in names]
            for n, t in zip(names, types, strict=True):
                if t == "VECTOR6D" and not self._known_vector(n):
                    self.unknown_outputs.add(n)
            fmt = struct.Struct(">B" + "".join(TYPE_FORMATS[t] for t in types))
            rate = min(freq, self.frequency) if freq > 0 else self.frequency
            sess.outputs = _OutputRecipe(names, fmt, rate)
            conn.sendall(_pack(mtype, b"\x01" + ",".join(types).encode()))
        elif mtype == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            names = [n for n in payload.decode("utf-8", "replace").split(",") if n]
            types = [input_type(n) for n in names]
            recipe_id = len(sess.inputs) + 1
            sess.inputs[recipe_id] = (names, types)
            conn.sendall(_pack(mtype, bytes([recipe_id]) + ",".join(types).encode()))
        elif mtype == RTDE_CONTROL_PACKAGE_START:
            sess.started = True
            conn.sendall(_pack(mtype, b"\x01"))
        elif mtype == RTDE_CONTROL_PACKAGE_PAUSE:
            sess.started = False
            conn.sendall(_pack(mtype, b"\x01"))
        elif mtype == RTDE_DATA_PACKAGE and payload:
            self._apply_inputs(sess, payload)

    @staticmethod
    def _known_vector(name: str) -> bool:
        return name in {
            "target_q",
            "target_qd",
            "target_qdd",
            "target_current",
            "target_moment",
            "actual_q",
            "actual_qd",
            "actual_qdd",
            "actual_current",
            "actual_moment",
            "joint_control_output",
            "actual_TCP_pose",
            "actual_TCP_speed",
            "actual_TCP_force",
            "target_TCP_pose",
            "target_TCP_speed",
            "joint_temperatures",
            "actual_joint_voltage",
            "ft_raw_wrench",
            "payload_inertia",
            "tcp_offset",
            "actual_current_window",
            "actual_current_as_torque",
        }

    def _apply_inputs(self, sess: _RTDESession, payload: bytes) -> None:
        recipe = sess.inputs.get(payload[0])
        if recipe is None:
            return
        names, types = recipe
        offset = 1
        updates: list[tuple[str, Any]] = []
        for name, kind in zip(names, types, strict=True):
            fmt = ">" + TYPE_FORMATS[kind]
            size = struct.calcsize(fmt)
            if offset + size > len(payload):
                break  # ur_rtde sends fewer fields than some recipes declare
            value = struct.unpack_from(fmt, payload, offset)
            offset += size
            updates.append((name, value[0] if len(value) == 1 else value))
        with self._lock:
            for name, value in updates:
                m = re.fullmatch(r"input_(int|double)_register_(\d+)", name)
                if m and int(m.group(2)) < 48:
                    regs = self._in_int if m.group(1) == "int" else self._in_double
                    regs[int(m.group(2))] = value

    def _data_package(self, recipe: _OutputRecipe) -> bytes:
        with self._lock:
            values: list[Any] = [1]
            for name in recipe.names:
                v = self._output_value(name)
                if isinstance(v, list | tuple | np.ndarray):
                    values.extend(v)
                else:
                    values.append(v)
        return _pack(RTDE_DATA_PACKAGE, recipe.fmt.pack(*values))

    def _output_value(self, name: str) -> Any:
        if name.startswith("output_int_register_"):
            return self._out_int[int(name.rsplit("_", 1)[1]) % 48]
        if name.startswith("output_double_register_"):
            return self._out_double[int(name.rsplit("_", 1)[1]) % 48]
        if name in ("actual_q", "target_q"):
            return self._q.tolist()
        if name in ("actual_qd", "target_qd"):
            return self._qd.tolist()
        if name in ("actual_TCP_pose", "target_TCP_pose"):
            return self._pose_vec.tolist()
        if name == "tcp_offset":
            return self._tcp_offset.tolist()
        if name == "timestamp":
            return self._now() - self._started_at
        if name == "runtime_state":
            return self._runtime_state
        if name == "robot_mode":
            return self._robot_mode
        if name == "safety_mode":
            return SAFETY_MODE_PROTECTIVE_STOP if self._protective_stop else SAFETY_MODE_NORMAL
        if name == "safety_status":
            return SAFETY_MODE_PROTECTIVE_STOP if self._protective_stop else SAFETY_MODE_NORMAL
        if name == "safety_status_bits":
            if self._protective_stop:
                return 1 << SAFETY_BIT_PROTECTIVE_STOPPED
            return 1 << SAFETY_BIT_NORMAL
        if name == "robot_status_bits":
            bits = 1 << ROBOT_BIT_POWER_ON if self._robot_mode != ROBOT_MODE_POWER_OFF else 0
            if self._runtime_state == RUNTIME_PLAYING:
                bits |= 1 << ROBOT_BIT_PROGRAM_RUNNING
            return bits
        if name == "joint_mode":
            return [253] * 6  # JOINT_RUNNING_MODE
        if name in ("speed_scaling", "target_speed_fraction"):
            return 1.0
        if name in ("actual_main_voltage", "actual_robot_voltage"):
            return 48.0
        if name == "joint_temperatures":
            return [30.0] * 6
        if name == "actual_execution_time":
            return 0.1
        kind = output_type(name)
        return [0] * int(TYPE_FORMATS[kind][0]) if TYPE_FORMATS[kind][0].isdigit() else 0


def serve_forever(
    host: str = "127.0.0.1", frequency: float = 500.0, time_scale: float = 1.0
) -> None:
    """Run a simulated UR controller until Ctrl-C or SIGTERM (`robolabel sim controller`)."""
    sim = URControllerSim(host=host, frequency=frequency, time_scale=time_scale)
    with contextlib.suppress(ValueError):  # not in the main thread: Ctrl-C only
        signal.signal(signal.SIGTERM, lambda *_: sim._stopping.set())
    sim.serve_forever()


class URControllerProcess:
    """The simulator in a child process, steered over its dashboard port.

    ur_rtde's constructors hold the GIL while they wait for the controller, so the client
    cannot share a process with `URControllerSim`. This starts
    `python -m robot_io.sim.ur_controller`, waits until the dashboard answers, and offers
    the fault hooks and the inspection of `URControllerSim` through `sim ...` dashboard
    commands. `stop()` terminates the process (the "controller went away" fault).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        frequency: float = 500.0,
        time_scale: float = 1.0,
        start_timeout_s: float = 20.0,
    ):
        self.host = host
        self.frequency = frequency
        self.time_scale = time_scale
        self.start_timeout_s = start_timeout_s
        self._proc: subprocess.Popen | None = None
        self._dash: socket.socket | None = None
        self._dash_buf = b""
        self._log: Any = None

    def start(self) -> URControllerProcess:
        if self._proc is not None and self._proc.poll() is None:
            return self
        cmd = [
            sys.executable,
            "-m",
            "robot_io.sim.ur_controller",
            "--host",
            self.host,
            "--frequency",
            str(self.frequency),
            "--time-scale",
            str(self.time_scale),
        ]
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
        self._log = tempfile.TemporaryFile()  # noqa: SIM115 - the child's stderr, kept open
        self._proc = subprocess.Popen(
            cmd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._log
        )
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            if self._proc.poll() is not None:
                self._proc = None
                lines = self.stderr_text().strip().splitlines() or ["(no output)"]
                raise RobotIOError(
                    f"simulated UR controller process exited during start-up: {lines[-1]}"
                )
            try:
                self._connect_dashboard()
                answer = self.command("sim state")
                # the ports may belong to another controller while this child fails to bind
                if answer.startswith("{") and json.loads(answer).get("pid") == self._proc.pid:
                    return self
                self._close_dashboard()
            except (OSError, ValueError):
                self._close_dashboard()
            if time.monotonic() > deadline:
                self.stop()
                raise RobotIOError(
                    f"simulated UR controller did not answer on {self.host}:{DASHBOARD_PORT} "
                    f"within {self.start_timeout_s} s"
                )
            time.sleep(0.05)

    def _connect_dashboard(self) -> None:
        self._close_dashboard()
        s = socket.create_connection((self.host, DASHBOARD_PORT), timeout=2.0)
        self._dash, self._dash_buf = s, b""
        self._readline()  # welcome

    def _close_dashboard(self) -> None:
        if self._dash is not None:
            with contextlib.suppress(OSError):
                self._dash.close()
            self._dash = None

    def _readline(self) -> str:
        assert self._dash is not None
        while b"\n" not in self._dash_buf:
            data = self._dash.recv(65536)
            if not data:
                raise ConnectionError("dashboard closed the connection")
            self._dash_buf += data
        line, self._dash_buf = self._dash_buf.split(b"\n", 1)
        return line.decode()

    def command(self, line: str) -> str:
        """Send one dashboard command line and return the answer line."""
        if self._dash is None:
            self._connect_dashboard()
        assert self._dash is not None
        self._dash.sendall(line.encode() + b"\n")
        return self._readline()

    def protective_stop(self) -> None:
        self.command("sim protective stop")

    def clear_protective_stop(self) -> None:
        self.command("sim clear protective stop")

    def state(self) -> dict[str, Any]:
        return json.loads(self.command("sim state"))

    def commands(self) -> list[dict[str, Any]]:
        """Every control-script command the simulated controller processed, in order."""
        return json.loads(self.command("sim commands"))

    def clear_commands(self) -> None:
        self.command("sim clear commands")

    def joints(self) -> np.ndarray:
        return np.array(self.state()["q"])

    def tool_pose(self) -> np.ndarray:
        return from_xyz_rotvec(self.state()["tcp_pose"])

    def set_joints(self, q: np.ndarray | list[float]) -> None:
        self.command("sim set joints " + json.dumps([float(x) for x in q]))

    @property
    def is_running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> None:
        """Terminate the process (SIGTERM, then SIGKILL) and wait for it."""
        self._close_dashboard()
        if self._proc is None:
            return
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=timeout_s)
        self._proc = None

    def stderr_text(self) -> str:
        """What the child process wrote to stderr so far (tracebacks, if any)."""
        if self._log is None:
            return ""
        self._log.seek(0)
        return self._log.read().decode(errors="replace")

    def __enter__(self) -> URControllerProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> None:
    import argparse

    p = argparse.ArgumentParser(description="simulated UR controller (RTDE, dashboard, script)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--frequency", type=float, default=500.0)
    p.add_argument("--time-scale", type=float, default=1.0)
    args = p.parse_args(argv)
    serve_forever(host=args.host, frequency=args.frequency, time_scale=args.time_scale)


if __name__ == "__main__":
    main()
