"""The session runner: background pass over the grid, then one pass per object round, with
background re-captures between rounds and at the end (the drift checks). With `clutter`
the rounds add one object each without clearing: round.json lists every object in the
workcell and records which pass the new one was added to (its background).

The plan is fixed when the session starts and stored in session.json, so a resumed
session (`Session.open(..., repair=True)`) replays the journal and continues at the first
missing (pass, view), never repeating or losing a capture; a view the operator skipped
counts as done. Every viewpoint is checked reachable and inside the workspace box before
the first motion. Each capture is taken by collector/capture.py (checks, re-captures,
device faults); a resumed session first sets the camera settings recorded in session.json
again, and refuses to go on when the camera cannot take them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.grids import ViewpointGrid, check_grid, make_grid
from collector.calibration_inputs import calibration_inputs
from collector.capture import CaptureLoop
from collector.config import CollectConfig
from collector.drift import DriftConfig, check_drift, describe
from collector.faults import Recovery
from collector.interrupt import CollectionInterrupted, InterruptGuard
from collector.operator import Operator, make_operator
from collector.progress import NoProgress
from datasets.atomic import DiskFullError
from datasets.errors import SessionError
from datasets.session import (
    BACKGROUND,
    Session,
    background_pass,
    is_background_pass,
    round_index,
    round_pass,
)
from robot_io.devices import Arm, Camera, make_arm, make_camera
from robot_io.errors import RobotIOError
from robot_io.types import WorkcellSpec


@dataclass
class Plan:
    """Passes in order, each with the objects placed during it and the views it takes."""

    passes: list[tuple[str, list[str], list[int]]]
    views: list[int]

    @classmethod
    def from_config(cls, cfg: CollectConfig, grid: ViewpointGrid) -> Plan:
        views = [vp.id for vp in grid.viewpoints]
        rounds = cfg.round_objects()
        again = cfg.drift.recapture_after(len(rounds))
        drift_views = cfg.drift.pick_views(views) if again else []
        passes: list[tuple[str, list[str], list[int]]] = [(BACKGROUND, [], views)]
        for i, name in enumerate(rounds):
            if i in again:
                passes.append((background_pass(i), [], drift_views))
            passes.append((round_pass(i), [name], views))
        if len(rounds) in again:
            passes.append((background_pass(len(rounds)), [], drift_views))
        return cls(passes, views)

    @property
    def total(self) -> int:
        return sum(len(v) for _, _, v in self.passes)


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
    if cfg.clutter and cfg.rounds != 1:
        raise SessionError(
            f"--clutter adds each object once (one round per object); expected --rounds 1, "
            f"got {cfg.rounds}"
        )
    if cfg.clutter and cfg.drift.every_rounds:
        raise SessionError(
            "--clutter never clears the workcell between rounds, so it cannot re-capture the "
            f"empty background after every {cfg.drift.every_rounds} rounds; drop --drift-every"
        )
    if cfg.operator_mistakes and not (cfg.clutter and cfg.auto_place):
        raise SessionError("--operator-mistakes needs --clutter --auto-place (the simulator)")
    if cfg.operator_mistakes:
        from collector.operator import parse_mistakes

        parse_mistakes(cfg.operator_mistakes)


def _build_devices(cfg: CollectConfig, workcell: WorkcellSpec) -> tuple[Arm, Camera]:
    camera_options = dict(cfg.camera_options)
    if cfg.camera == "sim":
        camera_options.setdefault("workcell", workcell.kind)
        camera_options.setdefault("seed", cfg.seed)
        if cfg.clutter:  # occlusion is measured against each object's whole silhouette
            camera_options.setdefault("full_masks", True)
    arm_options = dict(cfg.robot_options)
    if cfg.robot == "sim":
        arm_options.setdefault("seed", cfg.seed)
    arm, camera = make_arm(cfg.robot, arm_options), make_camera(cfg.camera, camera_options)
    if cfg.inject:
        from collector.inject import wrap_devices

        arm, camera = wrap_devices(cfg.inject, arm, camera, cfg.seed)
    return arm, camera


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
        config: CollectConfig | None = None,
    ):
        self.session = session
        self.arm = arm
        self.camera = camera
        self.operator = operator
        self.grid = grid
        self.plan = plan
        self.progress = progress or NoProgress()
        self.config = config or CollectConfig()
        self.T_tool_camera = session.T_tool_camera
        self.viewpoints = {vp.id: vp.T_world_camera for vp in grid.viewpoints}
        self.guard = InterruptGuard()
        self.injector = None
        if self.config.inject:
            from collector.inject import Injector

            self.injector = Injector(session, arm, camera, self.config.seed)
        recovery = Recovery(session, arm, camera, operator, self.T_tool_camera, self.config.faults)
        self.loop = CaptureLoop(
            session, arm, recovery, operator, self.config.checks, self.injector,
            interrupted=lambda: self.guard.requested,
        )  # fmt: skip

    def _done(self, pass_name: str, view: int) -> bool:
        return self.session.has(pass_name, view) or self.session.skipped(pass_name, view)

    def run(self) -> Session:
        check_grid(self.grid, self.arm, self.T_tool_camera)
        done = sum(self._done(p, v) for p, _, views in self.plan.passes for v in views)
        self.progress.start(self.plan.total, done)
        try:
            for pass_name, objects, views in self.plan.passes:
                missing = [v for v in views if not self._done(pass_name, v)]
                if missing:
                    self._prepare(pass_name, objects, len(missing) < len(views))
                    if self.injector is not None:
                        self.injector.pass_started(pass_name)
                    self.progress.pass_started(pass_name, objects)
                    for view in missing:
                        self._capture(pass_name, view)
                if pass_name != BACKGROUND and is_background_pass(pass_name):
                    self._check_drift(pass_name)
        finally:
            self.progress.stop()
        return self.session

    def _check_drift(self, pass_name: str) -> None:
        """Journal the drift of a finished background re-capture (once; also on resume)."""
        if any(e.get("pass") == pass_name for e in self.session.events_of("drift")):
            return
        if not self.session.captures(pass_name):
            return  # every view skipped
        self.operator.say(describe(check_drift(self.session, pass_name, self.config.drift)))

    def _prepare(self, pass_name: str, objects: list[str], resuming: bool) -> None:
        if is_background_pass(pass_name):
            self.operator.prepare_background(resuming, pass_name)
            return
        previous = None
        if (self.session.path / "rounds" / pass_name / "round.json").is_file():
            previous = self.session.round_info(pass_name)["objects"]
        if self.config.clutter:
            self._prepare_clutter(pass_name, objects[0], previous)
            return
        records = self.operator.prepare_round(pass_name, objects, previous)
        if previous is None:
            self.session.write_round(pass_name, records)

    def _prepare_clutter(self, pass_name: str, new: str, previous: list[dict] | None) -> None:
        """A clutter round: `new` goes into the workcell as the previous round left it."""
        index = round_index(pass_name)
        before = round_pass(index - 1) if index else BACKGROUND
        scene = self.session.round_info(before)["objects"] if index else []
        records = self.operator.prepare_clutter_round(pass_name, new, scene, previous)
        if previous is None:
            made = getattr(self.operator, "mistakes_made", {}).get(pass_name)
            note = f"simulated operator mistake: {made}" if made else ""
            self.session.write_round(
                pass_name, records, note, clutter={"new": new, "background": before}
            )

    def _capture(self, pass_name: str, view: int) -> None:
        where = f"{pass_name} view-{view:02d}"
        resume = f"continue with `robolabel collect --resume {self.session.path}`"
        try:
            with self.guard.capture():
                capture = self.loop.take(pass_name, view, self.viewpoints[view], self.T_tool_camera)
        except DiskFullError as e:
            raise DiskFullError(
                f"{where}: {e}. Captures so far are saved; free some space, then {resume}"
            ) from None
        except RobotIOError as e:
            if "--resume" in str(e):
                raise
            raise RobotIOError(f"{where}: {e}. Captures so far are saved; {resume}") from e
        self.progress.captured(pass_name, view, self.loop.robot_s, self.loop.capture_s)
        if capture is None:
            self.operator.say(f"{where} skipped (journaled)")
        if self.guard.requested:
            raise CollectionInterrupted(
                f"stopped by Ctrl-C after {where} ({len(self.session.captures())} captures "
                f"journaled, each whole); {resume}"
            )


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
            "settings": camera.read_settings(),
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
    ask: Callable[[str], str | None] = lambda message: None,
    progress: NoProgress | None = None,
    say: Callable[[str], None] | None = None,
) -> Session:
    """Start a new session in `out` and run it to the end."""
    validate_objects(cfg)
    cal = calibration_inputs(cfg)  # hand-eye, camera file, workcell pose
    workcell = cal.place(_workcell(cfg))
    grid = make_grid(workcell, cfg.grid)
    T_tool_camera = cal.T_tool_camera
    plan = Plan.from_config(cfg, grid)  # refuses bad drift views before anything moves
    arm, camera = _build_devices(cfg, workcell)
    with arm, camera:
        camera.follow(arm, T_tool_camera)
        check_grid(grid, arm, T_tool_camera)  # refuse before creating anything
        operator = make_operator(cfg.auto_place, camera, cfg.seed, ask, say, cfg.operator_mistakes)
        meta = _session_meta(cfg, workcell, camera, grid, T_tool_camera)
        cal.apply(meta, camera)
        session = Session.create(out, meta)
        return SessionRunner(session, arm, camera, operator, grid, plan, progress, cfg).run()


def apply_recorded_settings(session: Session, camera: Camera) -> None:
    """Set the camera settings of session.json again; SessionError with the reason when
    the camera cannot (frames taken under other settings would not match the first run's)."""
    recorded = session.meta.get("camera", {}).get("settings") or {}
    try:
        camera.apply_settings(recorded)
    except RobotIOError as e:
        raise SessionError(
            f"{session.path}: cannot resume with the camera settings recorded in "
            f"session.json ({e}); resume with the camera that started the session, or start "
            "a new session"
        ) from None


def resume(
    path: Path,
    ask: Callable[[str], str | None] = lambda message: None,
    progress: NoProgress | None = None,
    robot_options: dict[str, Any] | None = None,
    say: Callable[[str], None] | None = None,
) -> Session:
    """Continue an interrupted session at its first missing capture."""
    session = Session.open(path, repair=True)
    if "collect" not in session.meta:
        raise SessionError(
            f"{path}: session.json has no [collect] record; it was not collected by robolabel"
        )
    cfg = CollectConfig.from_dict(session.meta["collect"])
    if "drift" not in session.meta["collect"]:  # collected before drift checks: same plan
        cfg.drift = DriftConfig(at_end=False)
    cfg.robot_options.update(robot_options or {})  # e.g. the controller's new address
    workcell = WorkcellSpec.from_dict(session.meta["workcell"])
    grid = ViewpointGrid.from_dict(session.meta["grid"])
    arm, camera = _build_devices(cfg, workcell)
    with arm, camera:
        apply_recorded_settings(session, camera)
        camera.follow(arm, session.T_tool_camera)
        operator = make_operator(cfg.auto_place, camera, cfg.seed, ask, say, cfg.operator_mistakes)
        plan = Plan.from_config(cfg, grid)
        return SessionRunner(session, arm, camera, operator, grid, plan, progress, cfg).run()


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
    clutter: bool = False,
    operator_mistakes: str = "",
) -> Path:
    """A whole simulated session with auto-placement (for the demo, tests and benchmarks);
    clutter: the objects added one at a time without clearing (collect --clutter)."""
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
        clutter=clutter,
        operator_mistakes=operator_mistakes,
    )
    collect(cfg, out, progress=RichProgress() if progress else None)
    return Path(out)
