"""The session runner: background pass over the grid, then one pass per object round.

The plan is fixed when the session starts and stored in session.json, so a resumed
session (`Session.open(..., repair=True)`) replays the journal and continues at the first
missing (pass, view), never repeating or losing a capture. Every viewpoint is checked
reachable and inside the workspace box before the first motion.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.grids import ViewpointGrid, check_grid, make_grid
from collector.calibration_inputs import calibration_inputs
from collector.config import CollectConfig
from collector.operator import Operator, make_operator
from collector.progress import NoProgress
from datasets.errors import SessionError
from datasets.session import BACKGROUND, Session, round_pass
from robot_io.devices import Arm, Camera, make_arm, make_camera
from robot_io.errors import RobotIOError
from robot_io.poses import invert
from robot_io.types import WorkcellSpec


@dataclass
class Plan:
    """Passes in order, each with the objects placed during it."""

    passes: list[tuple[str, list[str]]]
    views: list[int]

    @classmethod
    def from_config(cls, cfg: CollectConfig, grid: ViewpointGrid) -> Plan:
        passes = [(BACKGROUND, [])] + [
            (round_pass(i), [name]) for i, name in enumerate(cfg.round_objects())
        ]
        return cls(passes, [vp.id for vp in grid.viewpoints])

    @property
    def total(self) -> int:
        return len(self.passes) * len(self.views)


def validate_objects(cfg: CollectConfig) -> None:
    """With the simulated camera, every object must be in the catalog (list them if not)."""
    if not cfg.objects:
        raise SessionError(
            "no objects given; pass --objects NAME[,NAME...] (see `robolabel sim objects`)"
        )
    if cfg.rounds < 1:
        raise SessionError(f"expected --rounds >= 1, got {cfg.rounds}")
    if cfg.camera == "sim":
        from robot_io.sim.objects import get_object

        for name in cfg.objects:
            get_object(name)


def _build_devices(cfg: CollectConfig, workcell: WorkcellSpec) -> tuple[Arm, Camera]:
    camera_options = dict(cfg.camera_options)
    if cfg.camera == "sim":
        camera_options.setdefault("workcell", workcell.kind)
        camera_options.setdefault("seed", cfg.seed)
    arm_options = dict(cfg.robot_options)
    if cfg.robot == "sim":
        arm_options.setdefault("seed", cfg.seed)
    return make_arm(cfg.robot, arm_options), make_camera(cfg.camera, camera_options)


def _workcell(cfg: CollectConfig) -> WorkcellSpec:
    spec = WorkcellSpec.default(cfg.workcell)
    if cfg.workcell_id:
        spec = WorkcellSpec(spec.kind, cfg.workcell_id, spec.size, spec.T_world_workcell)
    return spec


class SessionRunner:
    """Drives arm, camera and operator through a plan, writing a session archive."""

    def __init__(
        self,
        session: Session,
        arm: Arm,
        camera: Camera,
        operator: Operator,
        grid: ViewpointGrid,
        plan: Plan,
        progress: NoProgress | None = None,
    ):
        self.session = session
        self.arm = arm
        self.camera = camera
        self.operator = operator
        self.grid = grid
        self.plan = plan
        self.progress = progress or NoProgress()
        self.T_tool_camera = session.T_tool_camera
        self.viewpoints = {vp.id: vp.T_world_camera for vp in grid.viewpoints}

    def run(self) -> Session:
        check_grid(self.grid, self.arm, self.T_tool_camera)
        done = sum(self.session.has(p, v) for p, _ in self.plan.passes for v in self.plan.views)
        self.progress.start(self.plan.total, done)
        try:
            for pass_name, objects in self.plan.passes:
                missing = [v for v in self.plan.views if not self.session.has(pass_name, v)]
                if not missing:
                    continue
                resuming = len(missing) < len(self.plan.views)
                self._prepare(pass_name, objects, resuming)
                self.progress.pass_started(pass_name, objects)
                for view in missing:
                    self._capture(pass_name, view)
        finally:
            self.progress.stop()
        return self.session

    def _prepare(self, pass_name: str, objects: list[str], resuming: bool) -> None:
        if pass_name == BACKGROUND:
            self.operator.prepare_background(resuming)
            return
        previous = None
        if (self.session.path / "rounds" / pass_name / "round.json").is_file():
            previous = self.session.round_info(pass_name)["objects"]
        records = self.operator.prepare_round(pass_name, objects, previous)
        if previous is None:
            self.session.write_round(pass_name, records)

    def _capture(self, pass_name: str, view: int) -> None:
        target = self.viewpoints[view] @ invert(self.T_tool_camera)
        try:
            t0 = time.perf_counter()
            robot_s = self.arm.move_to(target)
            t1 = time.perf_counter()
            frame = self.camera.read()
            T_world_tool = self.arm.tool_pose()
        except RobotIOError as e:
            raise RobotIOError(
                f"{pass_name} view-{view:02d}: {e}. Captures so far are saved; continue with "
                f"`robolabel collect --resume {self.session.path}`"
            ) from e
        frame.T_world_camera = T_world_tool @ self.T_tool_camera
        self.session.write_capture(pass_name, view, frame, T_world_tool)
        capture_s = time.perf_counter() - t1
        self.progress.captured(pass_name, view, robot_s if robot_s else t1 - t0, capture_s)


def _session_meta(cfg: CollectConfig, workcell: WorkcellSpec, camera: Camera, grid, T_tool_camera):
    K = camera.intrinsics
    info = camera.info()
    return {
        "workcell": workcell.to_dict(),
        "camera": {
            "model": info.get("model", ""),
            "serial": info.get("serial", ""),
            "width": K.width,
            "height": K.height,
            "K": K.K.tolist(),
            "dist": list(K.dist),
        },
        "T_tool_camera": np.asarray(T_tool_camera).tolist(),
        "grid": grid.to_dict(),
        "objects": list(dict.fromkeys(cfg.objects)),
        "collect": cfg.to_dict(),
        "simulated": cfg.camera == "sim",
    }


def collect(
    cfg: CollectConfig,
    out: Path,
    ask: Callable[[str], None] = lambda message: None,
    progress: NoProgress | None = None,
) -> Session:
    """Start a new session in `out` and run it to the end."""
    validate_objects(cfg)
    cal = calibration_inputs(cfg)  # hand-eye, camera file, workcell pose
    workcell = cal.place(_workcell(cfg))
    grid = make_grid(workcell, cfg.grid)
    T_tool_camera = cal.T_tool_camera
    arm, camera = _build_devices(cfg, workcell)
    with arm, camera:
        camera.follow(arm, T_tool_camera)
        check_grid(grid, arm, T_tool_camera)  # refuse before creating anything
        operator = make_operator(cfg.auto_place, camera, cfg.seed, ask)
        meta = _session_meta(cfg, workcell, camera, grid, T_tool_camera)
        cal.apply(meta, camera)
        session = Session.create(out, meta)
        return SessionRunner(
            session, arm, camera, operator, grid, Plan.from_config(cfg, grid), progress
        ).run()


def resume(
    path: Path,
    ask: Callable[[str], None] = lambda message: None,
    progress: NoProgress | None = None,
    robot_options: dict[str, Any] | None = None,
) -> Session:
    """Continue an interrupted session at its first missing capture."""
    session = Session.open(path, repair=True)
    if "collect" not in session.meta:
        raise SessionError(
            f"{path}: session.json has no [collect] record; it was not collected by robolabel"
        )
    cfg = CollectConfig.from_dict(session.meta["collect"])
    cfg.robot_options.update(robot_options or {})  # e.g. the controller's new address
    workcell = WorkcellSpec.from_dict(session.meta["workcell"])
    grid = ViewpointGrid.from_dict(session.meta["grid"])
    arm, camera = _build_devices(cfg, workcell)
    with arm, camera:
        camera.follow(arm, session.T_tool_camera)
        operator = make_operator(cfg.auto_place, camera, cfg.seed, ask)
        return SessionRunner(
            session, arm, camera, operator, grid, Plan.from_config(cfg, grid), progress
        ).run()


def collect_sim_session(
    out: Path,
    workcell: str = "shelf_bin",
    objects: list[str] | None = None,
    rounds: int = 1,
    grid: str = "full",
    seed: int = 0,
    camera_options: dict[str, Any] | None = None,
    arm_options: dict[str, Any] | None = None,
    progress: bool = False,
) -> Path:
    """A whole simulated session with auto-placement (for the demo, tests and benchmarks)."""
    from collector.progress import RichProgress

    cfg = CollectConfig(
        workcell=workcell,
        grid=grid,
        objects=list(objects or []),
        rounds=rounds,
        auto_place=True,
        seed=seed,
        robot_options=dict(arm_options or {}),
        camera_options=dict(camera_options or {}),
    )
    collect(cfg, out, progress=RichProgress() if progress else None)
    return Path(out)
