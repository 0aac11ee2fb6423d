"""The simulated UR5e: kinematics, joint limits, motion time and pose repeatability error.

`tool_pose()` is what the arm reports (forward kinematics of its joints, i.e. the commanded
pose); `true_tool_pose()` is where the flange really is: the reported pose composed with a
fresh random repeatability error drawn at every move. The sim camera renders from the true
pose, the collector records the reported one, so the labeler sees realistic pose error.

With `settle_m` > 0 the arm has not quite come to rest when the camera exposes: the flange
oscillates about its true pose (`true_tool_pose(dt)`, dt seconds from the capture instant)
at `settle_hz`, along a direction, with a phase, drawn at every move. A UR5e stopping with
a camera on its flange rings at its first structural modes (a few to ~15 Hz) for a few
tenths of a second; the benchmark's 1 mm amplitude (and 1 mm / rotation_lever_m = 3.3 mrad
of rotation) at 8 Hz puts the capture pose 0-1 mm (0.64 mm on average) away from the
reported one and moves the camera ~1 mm and ~3 mrad during a 20 ms exposure: 2-3 px of
blur at 0.5 m (robot_io.sim.motion renders it).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from robot_io.devices import Arm, WorkspaceBox
from robot_io.errors import OutsideWorkspaceError, RobotIOError, UnreachableTargetError
from robot_io.motion_profile import trapezoid_time
from robot_io.poses import make_pose, small_perturbation, translation_distance
from robot_io.sim.kinematics import UR5E_JOINT_LIMIT, UR5eKinematics

# The usual UR "ready" pose: flange at about (-0.13, 0.49, 0.49) m above the default tote,
# tool z pointing down, tool x along world +x.
DEFAULT_HOME_JOINTS = (-math.pi / 2, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)


@dataclass
class SimArmConfig:
    """Options of the simulated UR5e (meters, radians, seconds).

    repeatability_m: position repeatability of the flange, 3 sigma per axis; the UR5e spec is
    +-0.03 mm. The orientation repeatability is repeatability_m / rotation_lever_m radians
    (3 sigma per axis): a point rotation_lever_m in front of the flange moves about as much
    from the rotation error as from the translation error. Raising repeatability_m (e.g. to
    simulate a worn arm or a bad hand-eye) scales both. settle_m: amplitude of the residual
    oscillation at the capture (flange position, m; rotation settle_m / rotation_lever_m
    rad), 0 = at rest; settle_hz: its frequency (see the module docstring). realtime:
    move_to sleeps for the motion time. settle_s: the settle time the arm reports
    (`Arm.settle_s`, the collector waits it out before a capture; 0: none).
    """

    workspace: WorkspaceBox = field(default_factory=WorkspaceBox)
    max_linear_speed: float = 0.25
    max_linear_accel: float = 1.2
    max_joint_speed: float = math.pi  # UR5e: 180 deg/s on every joint
    max_joint_accel: float = 4.0
    repeatability_m: float = 3e-5
    rotation_lever_m: float = 0.3
    seed: int = 0
    realtime: bool = False
    settle_s: float = 0.0
    home_joints: tuple[float, ...] = DEFAULT_HOME_JOINTS
    joint_limit: float = UR5E_JOINT_LIMIT  # +- on every joint
    settle_m: float = 0.0
    settle_hz: float = 8.0

    def __post_init__(self) -> None:
        if isinstance(self.workspace, dict):  # from a TOML/JSON config
            self.workspace = WorkspaceBox(**self.workspace)
        self.workspace = WorkspaceBox(
            tuple(float(v) for v in self.workspace.min_xyz),
            tuple(float(v) for v in self.workspace.max_xyz),
        )
        self.home_joints = tuple(float(v) for v in self.home_joints)
        if len(self.home_joints) != 6:
            raise RobotIOError(f"expected 6 home_joints, got {len(self.home_joints)}")
        positive = (
            "max_linear_speed", "max_linear_accel", "max_joint_speed", "max_joint_accel",
            "settle_hz",
        )  # fmt: skip
        for name in (*positive, "rotation_lever_m"):
            if getattr(self, name) <= 0:
                raise RobotIOError(f"expected {name} > 0, got {getattr(self, name)}")
        for name in ("repeatability_m", "settle_m"):
            if getattr(self, name) < 0:
                raise RobotIOError(f"expected {name} >= 0, got {getattr(self, name)}")

    @property
    def sigma_t(self) -> float:
        """Per-axis standard deviation of the flange position error (m)."""
        return self.repeatability_m / 3.0

    @property
    def sigma_r(self) -> float:
        """Per-axis standard deviation of the flange rotation error (rad)."""
        return self.repeatability_m / self.rotation_lever_m / 3.0


class SimArm(Arm):
    """A UR5e that moves instantly (or in real time) and reports its commanded pose.

    move_to checks the workspace box first, then inverse kinematics nearest to the current
    joints; nothing moves when either fails.
    """

    Config = SimArmConfig

    def __init__(self, config: SimArmConfig | None = None, **options: Any) -> None:
        if config is None:
            config = SimArmConfig(**options)
        elif options:
            config = dataclasses.replace(config, **options)
        self.config = config
        self.workspace = config.workspace
        lim = config.joint_limit
        self.kinematics = UR5eKinematics(joint_limits=((-lim,) * 6, (lim,) * 6))
        self._rng = np.random.default_rng(config.seed)
        self._q = np.array(config.home_joints, dtype=np.float64)
        if not self.kinematics.within_limits(self._q):
            raise RobotIOError(f"home_joints {list(config.home_joints)} are outside +-{lim} rad")
        self._error = self._draw_error()
        self._settle_rng = np.random.default_rng([config.seed, 0x5E7])
        self._settle = self._draw_settle()
        self._connected = False
        self.last_motion_time = 0.0
        self.motion_time_total = 0.0
        self.moves = 0

    def __repr__(self) -> str:
        return f"SimArm(seed={self.config.seed}, repeatability_m={self.config.repeatability_m})"

    # ---- Device ------------------------------------------------------------------------

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    # ---- state -------------------------------------------------------------------------

    def joints(self) -> np.ndarray:
        """(6,) joint angles in radians."""
        return self._q.copy()

    def tool_pose(self) -> np.ndarray:
        """(4, 4) T_world_tool as reported: forward kinematics of the joints."""
        return self.kinematics.fk(self._q)

    @property
    def settle_s(self) -> float:
        return self.config.settle_s

    def tool_speed(self) -> float:
        """0.0: a simulated move is over (instantly, or after its real-time sleep) when
        move_to returns. The residual oscillation of settle_m is the structure's, which the
        joint encoders (hence the reported speed) of a real arm do not see either."""
        return 0.0

    def true_tool_pose(self, dt: float = 0.0) -> np.ndarray:
        """(4, 4) T_world_tool where the flange really is (reported pose @ this move's error),
        dt seconds after the capture instant (only matters while it settles)."""
        T = self.tool_pose() @ self._error
        if self._settle is None:
            return T
        u_t, u_r, phase = self._settle
        c = self.config
        a = np.sin(2.0 * np.pi * c.settle_hz * dt + phase)
        R = Rotation.from_rotvec(u_r * (a * c.settle_m / c.rotation_lever_m)).as_matrix()
        return T @ make_pose(R, u_t * (a * c.settle_m))

    @property
    def settling(self) -> bool:
        """True when the flange still oscillates at the capture (settle_m > 0)."""
        return self._settle is not None

    def _draw_error(self) -> np.ndarray:
        return small_perturbation(self._rng, self.config.sigma_t, self.config.sigma_r)

    def _draw_settle(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """This move's oscillation: unit translation and rotation directions, and phase."""
        if self.config.settle_m <= 0:
            return None
        u = self._settle_rng.normal(size=(2, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        return u[0], u[1], float(self._settle_rng.uniform(0.0, 2.0 * np.pi))

    # ---- planning ----------------------------------------------------------------------

    def solve(self, T_world_tool: np.ndarray, what: str = "target") -> np.ndarray:
        """(6,) joints for a (4, 4) flange pose: box check, then IK nearest to the joints.

        Raises OutsideWorkspaceError or UnreachableTargetError; moves nothing.
        """
        T = np.asarray(T_world_tool, dtype=np.float64)
        if T.shape != (4, 4):
            raise RobotIOError(f"expected a (4, 4) {what} pose, got shape {T.shape}")
        self.workspace.check(T, what)
        try:
            return self.kinematics.ik_nearest(T, self._q)
        except UnreachableTargetError as e:
            raise UnreachableTargetError(f"{what}: {e}") from None

    def check_reachable(self, T_world_tool: np.ndarray, what: str = "target") -> None:
        """Raise OutsideWorkspaceError / UnreachableTargetError without moving."""
        self.solve(T_world_tool, what)

    def motion_time(self, q_target: np.ndarray) -> float:
        """Seconds from the current joints to q_target: the slowest of the linear tool path
        and every joint, each under its own trapezoidal profile."""
        q_target = np.asarray(q_target, dtype=np.float64)
        c = self.config
        linear = translation_distance(self.kinematics.fk(self._q), self.kinematics.fk(q_target))
        times = [trapezoid_time(linear, c.max_linear_speed, c.max_linear_accel)]
        times += [
            trapezoid_time(dq, c.max_joint_speed, c.max_joint_accel)
            for dq in np.abs(q_target - self._q)
        ]
        return max(times)

    # ---- motion ------------------------------------------------------------------------

    def move_to(self, T_world_tool: np.ndarray) -> float:
        """Move the flange to a (4, 4) pose; return the motion time in seconds."""
        self._require_connected()
        return self._execute(self.solve(T_world_tool))

    def move_joints(self, q: np.ndarray | list[float]) -> float:
        """Move to (6,) joint angles (checked against limits and the box); return seconds."""
        self._require_connected()
        q = np.asarray(q, dtype=np.float64).reshape(6)
        if not self.kinematics.within_limits(q):
            raise UnreachableTargetError(
                f"expected joints within +-{self.config.joint_limit:.4f} rad, got "
                f"{np.round(q, 4).tolist()}; nothing moved"
            )
        T = self.kinematics.fk(q)
        if not self.workspace.contains(T):
            raise OutsideWorkspaceError(
                f"joints {np.round(q, 4).tolist()} put the tool at "
                f"{np.round(T[:3, 3], 4).tolist()} m, outside the workspace box "
                f"min={list(self.workspace.min_xyz)} max={list(self.workspace.max_xyz)}; "
                "nothing moved"
            )
        return self._execute(q)

    def home(self) -> float:
        """Move to the configured home joints."""
        return self.move_joints(np.array(self.config.home_joints))

    sleep = staticmethod(time.sleep)  # how realtime waits out a motion (a test may swap it)

    def _execute(self, q: np.ndarray) -> float:
        seconds = self.motion_time(q)
        if self.config.realtime and seconds > 0:
            self.sleep(seconds)
        self._q = np.array(q, dtype=np.float64)
        self._error = self._draw_error()
        self._settle = self._draw_settle()
        self.last_motion_time = seconds
        self.motion_time_total += seconds
        self.moves += 1
        return seconds
