"""`robolabel calibrate workcell SESSION`: register the workcell from a session's background
pass and write the pose into the session (and, optionally, a workcell pose file for
`collect --workcell-pose`).

The registration itself is calibration.workcell (arrays in, pose out); this module is the
session-facing part, here because calibration sits below datasets and cannot read sessions.
It also computes the background spread (calibration.spread) from the same clouds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.errors import CalibrationError
from calibration.spread import Spread, background_spread
from calibration.workcell import (
    WorkcellFit,
    model_points,
    register_workcell,
    workcell_pose_record,
    write_workcell_pose_file,
)
from datasets.clouds import background_clouds
from datasets.session import BACKGROUND, Session
from robot_io.types import WorkcellSpec


@dataclass
class WorkcellCalibration:
    fit: WorkcellFit
    spread: Spread
    version: int  # the session's new version (unchanged with dry_run)
    record: dict[str, Any]


def session_spread(session: Session, stride: int = 4) -> Spread:
    """The background spread of a session (with the mount offset when the journal has the
    arm's poses)."""
    views, clouds = background_clouds(session, stride)
    tools = [session.get(BACKGROUND, v).T_world_tool for v in views]
    return background_spread(clouds, views, tools)


def calibrate_session_workcell(
    path: Path, model: str = "sim", out: Path | None = None, dry_run: bool = False
) -> WorkcellCalibration:
    """Register the workcell model to the session's fused background cloud and write the
    pose as a new session version (the old pose stays in the journal); `out`: also write a
    workcell pose file; `dry_run`: write nothing."""
    session = Session.open(Path(path))
    if out is not None and Path(out).exists():
        raise CalibrationError(f"{out} already exists; choose another --out")
    spec = WorkcellSpec.from_dict(session.meta["workcell"])
    views, clouds = background_clouds(session, stride=2)
    pts, normals = model_points(model, spec)
    fit = register_workcell(np.concatenate(clouds), pts, normals, spec.T_world_workcell)
    tools = [session.get(BACKGROUND, v).T_world_tool for v in views]
    spread = background_spread([c[::2] for c in clouds], views, tools)
    record = workcell_pose_record(fit, spec, {
        "model": model, "session": str(session.path), "session_version": session.version,
        "spread": spread.to_dict(),
    })  # fmt: skip
    version = session.version
    if not dry_run:
        session.set_workcell_pose(
            fit.T_world_workcell,
            {"model": model, "fitness": fit.fitness, "rmse_mm": fit.rmse_mm, "how": fit.how},
        )
        version = session.version
        if out is not None:
            write_workcell_pose_file(Path(out), record)
    return WorkcellCalibration(fit, spread, version, record)
