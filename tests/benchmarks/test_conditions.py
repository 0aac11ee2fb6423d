"""The accuracy benchmark's conditions: each real-sensor one changes what the camera captures.

A condition whose options do nothing would score like `nominal` and prove nothing; here
every condition's background and round frames differ from nominal ones taken the same way.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from benchmarks.accuracy import CONDITIONS
from robot_io.poses import invert
from robot_io.sim.arm import SimArm
from robot_io.sim.bench import T_TOOL_CAMERA, bench_viewpoints
from robot_io.sim.camera import SimCamera
from robot_io.sim.conditions import SENSOR_CONDITIONS

ORIGINAL = ["nominal", "lighting change", "background moved", "arm repeatability", "depth noise x2"]


def test_sensor_conditions_follow_the_original_ones():
    """Appended, so the original rows keep their session seeds (seed * 100 + index)."""
    assert list(CONDITIONS)[: len(ORIGINAL)] == ORIGINAL
    assert list(CONDITIONS)[len(ORIGINAL) :] == list(SENSOR_CONDITIONS)


@cache
def _nominal() -> list:
    return _frames({})


def _frames(options: dict) -> list:
    cam = SimCamera(workcell="shelf_bin", seed=5, **options.get("camera", {}))
    cam.connect()
    arm = SimArm(seed=5, **options.get("arm", {}))
    arm.connect()
    cam.follow(arm, T_TOOL_CAMERA)
    out = []
    for kind, index in (("background", None), ("round", 0)):
        cam.world.begin_pass(kind, index)
        if kind == "round":
            cam.world.place(["tea_box"], rng=np.random.default_rng(1))
        for T in bench_viewpoints(cam, 15)[::14]:  # the grid's two outer corners
            arm.move_to(T @ invert(T_TOOL_CAMERA))
            out.append(cam.read())
    return out


@pytest.mark.parametrize("name", list(SENSOR_CONDITIONS))
def test_every_sensor_condition_changes_the_frames(name):
    nominal, changed = _nominal(), _frames(SENSOR_CONDITIONS[name])
    # the sensor noise is the same stream in both, so any difference is the condition's
    diff_depth = [
        np.mean(np.abs(a.depth - b.depth) > 0.002) for a, b in zip(nominal, changed, strict=True)
    ]
    diff_color = [
        np.mean(np.abs(a.color.astype(int) - b.color.astype(int)) > 6)
        for a, b in zip(nominal, changed, strict=True)
    ]
    assert max(max(diff_depth), max(diff_color)) > 0.002, (diff_depth, diff_color)
    # the ground truth stays the placed object's visible mask
    for f in changed:
        assert set(np.unique(f.ground_truth["mask"])) <= {0, 1}
