"""The robot behind the simulated controller's ports, and ur_rtde's control script on it.

`ControlScript` holds a simulated UR5e (joints, TCP offset, robot and safety modes) and
emulates ur_rtde's control script: it reads `input_int_register_0` (command id) with the
arguments in `input_double_register_0..13` and `input_int_register_1`, answers through
`output_int_register_0` (1 ready, 2 done), `output_int_register_1`,
`output_double_register_0..5` and the async-progress register `output_int_register_2`, and
reports `runtime_state` 2 while it runs. moveJ / moveL run over time under the commanded
speed and acceleration (`robot_io.motion_profile`; `time_scale` shrinks the durations for
tests), along a joint-space or a straight tool path (`motion.py`).

Every method takes `lock` itself; `step()` is called by the controller loop at the RTDE
frequency, `run_pending_plan()` from the same loop outside the lock (IK along a long path
takes a while and the streams must not wait for it). Fault hooks for tests:
`protective_stop()`, `clear_protective_stop()`, and `trigger_at(fraction, action)`, which
fires an action when the next motion has covered that fraction of its path, so a test can
stop the arm part way at a state instead of after a guessed delay.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from robot_io.errors import RobotIOError, UnreachableTargetError
from robot_io.poses import from_xyz_rotvec, to_xyz_rotvec
from robot_io.sim.ur_controller.codec import KNOWN_VECTOR6D_OUTPUTS, output_type, zero_value
from robot_io.sim.ur_controller.motion import Motion, plan_line

CONTROLLER_VERSION = (5, 11, 1, 108318)  # PolyScope 5.11: minor >= 4 keeps ur_rtde happy
SERIAL_NUMBER = "20235500001"
MAX_LOG = 10000  # commands and errors kept for inspection

# runtime_state, robot_mode, safety_mode values and status bits.
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2
ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = 3, 5, 7
ROBOT_MODE_NAMES = {3: "POWER_OFF", 5: "IDLE", 7: "RUNNING"}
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
TRIGGER_ACTIONS = ("protective stop", "shutdown")


@dataclass
class _PlanJob:
    """A move command waiting to be planned: command id, start joints, target, caps."""

    cmd: int
    q0: np.ndarray
    target: np.ndarray
    v: float
    a: float
    asynchronous: bool


class ControlScript:
    """A simulated UR5e running an emulation of ur_rtde's control script (see the module)."""

    def __init__(
        self,
        frequency: float,
        kinematics: Any = None,
        time_scale: float = 1.0,
        q_home: np.ndarray | list[float] | None = None,
    ):
        if time_scale < 0:
            raise RobotIOError(f"expected time_scale >= 0, got {time_scale}")
        if kinematics is None:
            from robot_io.sim.kinematics import UR5eKinematics

            kinematics = UR5eKinematics()
        self.kinematics = kinematics
        self.frequency = float(frequency)
        self.time_scale = float(time_scale)
        self.lock = threading.RLock()
        self.started_at = time.monotonic()
        q0 = self._default_home() if q_home is None else np.asarray(q_home, dtype=np.float64)
        self._q = np.array(q0, dtype=np.float64).reshape(6)
        self._qd = np.zeros(6)
        self._tcp_offset = np.zeros(6)
        self._pose_vec = np.zeros(6)
        self._tcp_speed = np.zeros(6)
        self._update_pose()
        self._in_int = [0] * 48
        self._in_double = [0.0] * 48
        self._out_int = [0] * 48
        self._out_double = [0.0] * 48
        self.runtime_state = RUNTIME_STOPPED
        self.robot_mode = ROBOT_MODE_RUNNING
        self.is_protective_stopped = False
        self._executing = False
        self._motion: Motion | None = None
        self._plan_job: _PlanJob | None = None
        self._blocking = False
        self._async_op_id = 0
        self._async_wr_count = 0
        self._last_script: str | None = None
        self._stop_reason = ""
        self._last_motion: dict[str, Any] | None = None
        self._trigger: tuple[float, str] | None = None
        self.on_shutdown: Callable[[], None] | None = None  # set by the servers
        self.scripts_received = 0
        self.commands: list[dict[str, Any]] = []
        self.errors: list[str] = []

    def _default_home(self) -> np.ndarray:
        home = getattr(self.kinematics, "q_home", None)
        if home is None:
            with contextlib.suppress(ImportError, AttributeError):
                from robot_io.sim import arm as sim_arm

                home = getattr(sim_arm, "DEFAULT_HOME_JOINTS", None)
        if home is None:
            home = [0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0]
        return np.asarray(home, dtype=np.float64)

    @staticmethod
    def now() -> float:
        return time.monotonic()

    # ----------------------------------------------------------- state and hooks

    def _update_pose(self) -> None:
        T = np.asarray(self.kinematics.fk(self._q), dtype=np.float64)
        if np.any(self._tcp_offset):
            T = T @ from_xyz_rotvec(self._tcp_offset)
        self._pose_vec = to_xyz_rotvec(T)

    def joints(self) -> np.ndarray:
        """(6,) current joint angles in radians."""
        with self.lock:
            return self._q.copy()

    def tool_pose(self) -> np.ndarray:
        """(4, 4) current T_world_tool (the pose streamed as actual_TCP_pose)."""
        with self.lock:
            return from_xyz_rotvec(self._pose_vec)

    def set_joints(self, q: np.ndarray | list[float]) -> None:
        """Teleport the arm (no motion, no command); for test set-up."""
        with self.lock:
            if self._blocking:  # a synchronous move in progress ends here
                self._out_int[0] = 2
            self._halt_motion()
            self._q = np.asarray(q, dtype=np.float64).reshape(6).copy()
            self._qd[:] = 0.0
            self._tcp_speed[:] = 0.0
            self._update_pose()

    def protective_stop(self) -> None:
        """Stop the arm where it is as a protective stop would: safety_status_bits bit 2,
        safety_mode 3, control script stopped (ur_rtde must re-upload it once cleared)."""
        with self.lock:
            self._halt_motion()
            self.is_protective_stopped = True
            self._stop_program("protective stop")

    def clear_protective_stop(self) -> None:
        """What `unlock protective stop` on the dashboard does; the script stays stopped."""
        with self.lock:
            self.is_protective_stopped = False

    def trigger_at(self, fraction: float, action: str) -> None:
        """Fire `action` ("protective stop" or "shutdown") when the next motion reaches
        `fraction` (0 < fraction < 1) of its path; one-shot."""
        if action not in TRIGGER_ACTIONS:
            raise RobotIOError(f"expected a trigger action in {TRIGGER_ACTIONS}, got {action!r}")
        if not 0.0 < fraction < 1.0:
            raise RobotIOError(f"expected 0 < fraction < 1, got {fraction}")
        with self.lock:
            self._trigger = (float(fraction), action)

    def state(self) -> dict[str, Any]:
        """A JSON-friendly snapshot: joints, TCP pose vector, modes, the last motion."""
        with self.lock:
            motion = self._motion
            return {
                "pid": os.getpid(),
                "q": self._q.tolist(),
                "tcp_pose": self._pose_vec.tolist(),
                "runtime_state": self.runtime_state,
                "robot_mode": self.robot_mode,
                "protective_stop": self.is_protective_stopped,
                "moving": motion is not None,
                "motion_fraction": None if motion is None else motion.fraction_at(self.now()),
                "last_motion": self._last_motion,
                "trigger": None if self._trigger is None else list(self._trigger),
                "scripts_received": self.scripts_received,
                "commands": len(self.commands),
                "errors": list(self.errors),
                "stop_reason": self._stop_reason,
            }

    # ----------------------------------------------------------- program control

    def _halt_motion(self) -> None:
        self._plan_job = None
        if self._motion is not None:
            self._q, _ = self._motion.joints_at(self.now())
            self._motion = None
            self._qd[:] = 0.0
            self._tcp_speed[:] = 0.0
            self._update_pose()
        self._blocking = False

    def _stop_program(self, why: str) -> None:
        self._plan_job = None
        if self.runtime_state == RUNTIME_PLAYING and self._motion is not None:
            self._halt_motion()
        if self.runtime_state == RUNTIME_PLAYING:
            self._signal_async(-1)
        self.runtime_state = RUNTIME_STOPPED
        self._executing = False
        self._blocking = False
        self._stop_reason = why

    def stop_program(self, why: str) -> None:
        with self.lock:
            self._stop_program(why)

    def _start_program(self, text: str) -> bool:
        self._last_script = text
        if self.is_protective_stopped or self.robot_mode != ROBOT_MODE_RUNNING:
            self.errors.append(
                "script not started: "
                + ("protective stop active" if self.is_protective_stopped else "robot not running")
            )
            return False
        self._halt_motion()
        self.runtime_state = RUNTIME_PLAYING
        self._executing = False
        self._signal_async(-1)  # reset_async_progress()
        self._out_int[0] = 1  # signal_ready()
        return True

    def receive_script(self, text: str) -> None:
        """A script arrived on port 30003: it counts as ur_rtde's control script starting."""
        with self.lock:
            self.scripts_received += 1
            self._start_program(text)

    def play(self) -> bool:
        """Dashboard `play`: start the last script again."""
        with self.lock:
            return self._last_script is not None and self._start_program(self._last_script)

    def power_off(self) -> None:
        with self.lock:
            self._stop_program("power off")
            self.robot_mode = ROBOT_MODE_POWER_OFF

    def set_robot_mode(self, mode: int) -> None:
        with self.lock:
            self.robot_mode = mode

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

    def step(self) -> _PlanJob | None:
        """One controller cycle: advance the motion, run the script; returns a move that
        waits to be planned (hand it to run_pending_plan outside the lock)."""
        with self.lock:
            self._step(self.now())
            return self._plan_job

    def _step(self, now: float) -> None:
        if self._motion is not None:
            if self._trigger is not None and self._motion.fraction_at(now) >= self._trigger[0]:
                self._fire_trigger()
                return
            q_prev, pose_prev = self._q, self._pose_vec
            self._q, done = self._motion.joints_at(now)
            self._qd = (self._q - q_prev) * self.frequency
            self._update_pose()
            self._tcp_speed = (self._pose_vec - pose_prev) * self.frequency
            if done:
                motion, self._motion = self._motion, None
                self._qd[:] = 0.0
                self._tcp_speed[:] = 0.0
                if motion.asynchronous:
                    self._signal_async(-1)
                elif self._blocking:
                    self._blocking = False
                    self._out_int[0] = 2  # signal_done_with_cmd()
        if self.runtime_state != RUNTIME_PLAYING or self._blocking:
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

    def _fire_trigger(self) -> None:
        """Stop the motion exactly at the trigger's path fraction (however late this cycle
        runs on a busy machine), then protective-stop or shut the controller down."""
        assert self._trigger is not None and self._motion is not None
        fraction, action = self._trigger
        self._trigger = None
        self._q = self._motion.joints_at_fraction(fraction)
        self._motion = None
        self._qd[:] = 0.0
        self._tcp_speed[:] = 0.0
        self._update_pose()
        if action == "protective stop":
            self.protective_stop()
            return
        self._halt_motion()  # shutdown: the controller goes away with the arm part way
        if self.on_shutdown is not None:
            threading.Thread(target=self.on_shutdown, name="ur-sim-shutdown", daemon=True).start()

    def _args(self, n: int, start: int = 0) -> np.ndarray:
        return np.array(self._in_double[start : start + n], dtype=np.float64)

    def _log_error(self, text: str) -> None:
        self.errors.append(text)
        del self.errors[:-MAX_LOG]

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
            self._log_error(f"{name}: {e}")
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

    def run_pending_plan(self, job: _PlanJob) -> None:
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
                q_samples, length = plan_line(job.q0, self._fk(job.q0), T1, self._ik)
            error = None
        except (RobotIOError, ValueError) as e:
            error = e
        with self.lock:
            if self._plan_job is not job:
                return  # stopped, protective-stopped or replaced meanwhile
            self._plan_job = None
            if error is not None:
                # URScript raises a runtime error and the program stops (as on the real arm)
                self._log_error(f"{name}: {error}")
                self._stop_program(f"{name}: {error}")
                return
            self._motion = Motion(
                kind, q_samples, length, job.v, job.a, self.now(), self.time_scale,
                job.asynchronous,
            )  # fmt: skip
            self._last_motion = self._motion.describe()
            if job.asynchronous:
                self._signal_async(0)
                self._blocking = False
                self._out_int[0] = 2  # done: the move runs on in the background

    # ------------------------------------------------------------------ RTDE side

    def apply_inputs(self, updates: list[tuple[str, Any]]) -> None:
        """Write input_int/double_register_N values a client sent."""
        with self.lock:
            for name, value in updates:
                m = re.fullmatch(r"input_(int|double)_register_(\d+)", name)
                if m and int(m.group(2)) < 48:
                    regs = self._in_int if m.group(1) == "int" else self._in_double
                    regs[int(m.group(2))] = value

    def output_values(self, names: list[str]) -> list[Any]:
        """The current value of each output field, in one consistent snapshot."""
        with self.lock:
            return [self._output_value(n) for n in names]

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
        if name in ("actual_TCP_speed", "target_TCP_speed"):
            return self._tcp_speed.tolist()
        if name == "tcp_offset":
            return self._tcp_offset.tolist()
        if name == "timestamp":
            return self.now() - self.started_at
        if name == "runtime_state":
            return self.runtime_state
        if name == "robot_mode":
            return self.robot_mode
        if name in ("safety_mode", "safety_status"):
            return SAFETY_MODE_PROTECTIVE_STOP if self.is_protective_stopped else SAFETY_MODE_NORMAL
        if name == "safety_status_bits":
            if self.is_protective_stopped:
                return 1 << SAFETY_BIT_PROTECTIVE_STOPPED
            return 1 << SAFETY_BIT_NORMAL
        if name == "robot_status_bits":
            bits = 1 << ROBOT_BIT_POWER_ON if self.robot_mode != ROBOT_MODE_POWER_OFF else 0
            if self.runtime_state == RUNTIME_PLAYING:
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
        return zero_value(output_type(name))

    @staticmethod
    def known_output(name: str) -> bool:
        """Whether a VECTOR6D-typed output name is one a real controller knows."""
        return output_type(name) != "VECTOR6D" or name in KNOWN_VECTOR6D_OUTPUTS
