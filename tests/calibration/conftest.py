"""Shared calibration fixtures: a board, the simulated rig's truth (benchmarks.calibration:
a distorted camera, a mount and a workcell pose off their nominal values), one station run."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.calibration import sim_camera_options, start_pose, truth
from calibration.board import BoardSpec
from calibration.hand_eye import default_T_tool_camera
from calibration.procedures import run_stations
from robot_io.sim.arm import SimArm
from robot_io.sim.camera import SimCamera


@pytest.fixture(scope="session")
def board() -> BoardSpec:
    return BoardSpec()


@pytest.fixture(scope="session")
def rig() -> dict:
    """The truth of the simulated tote rig."""
    return truth("tote")


def sim_devices(rig: dict, board: BoardSpec, seed: int = 0, **camera: object):
    """A SimArm and a SimCamera that lays `board` in the tote, with the rig's truth."""
    cam = SimCamera(**{**sim_camera_options(rig, "tote", seed, board.to_dict()), **camera})
    return SimArm(seed=seed), cam


@pytest.fixture(scope="session")
def station_run(tmp_path_factory, rig, board):
    """All stations of the tote rig, captured once (read-only for the tests)."""
    folder = tmp_path_factory.mktemp("stations") / "run"
    arm, cam = sim_devices(rig, board)
    with arm, cam:
        cam.follow(arm, default_T_tool_camera())
        return run_stations(
            arm, cam, board, folder, default_T_tool_camera(), cam.intrinsics,
            start_pose=start_pose("tote", board), settle=lambda a: a.tool_pose(),
        )  # fmt: skip


def copy_run(run, dst: Path):
    import shutil

    from calibration.stations import StationRun

    shutil.copytree(run.path, dst)
    return StationRun.open(dst)
