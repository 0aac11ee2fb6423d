"""`robolabel bench sim`: the cost of one simulated 640x480 RGB-D frame on one core.

Renders a shelf bin (or tote) with one object from the 15 (18) viewpoints of the paper's grid
(the poses calibration/grids.py makes, rebuilt here with `look_at` because robot_io may not
import calibration), ray casting with one thread and OpenCV limited to one thread. Then the
whole `SimCamera.read()` per real-sensor condition (robot_io.sim.conditions) beside the
nominal one: what each condition adds to a frame.
"""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np

from robot_io.poses import invert, look_at, make_pose
from robot_io.sim.arm import SimArm
from robot_io.sim.camera import SimCamera
from robot_io.sim.conditions import SENSOR_CONDITIONS

# The paper's grids as calibration/grids.py builds them (robot_io may not import calibration):
# (rows, cols, standoff m, half spread across, half spread along), aim shrink 0.5.
_GRIDS = {"shelf_bin": (3, 5, 0.38, 0.12, 0.06), "tote": (3, 6, 0.35, 0.20, 0.09)}


def bench_viewpoints(camera: SimCamera, n: int = 15) -> list[np.ndarray]:
    """n T_world_camera poses cycling over the workcell's viewpoint grid (row-major), each
    looking at the interior center (tote: floor center) moved by half its grid offset."""
    spec = camera.world.workcell
    T = spec.T_world_workcell
    w, d, h = spec.size
    rows, cols, standoff, sx, sy = _GRIDS[spec.kind]
    poses = []
    for i in range(n):
        r, c = divmod(i % (rows * cols), cols)
        a = np.linspace(-sx, sx, cols)[c]
        b = np.linspace(sy, -sy, rows)[r]
        if spec.kind == "shelf_bin":
            eye, aim, up = [a, -d / 2 - standoff, h / 2 + b], [a / 2, 0.0, h / 2 + b / 2], [0, 0, 1]
        else:
            eye, aim, up = [a, b, h + standoff], [a / 2, b / 2, 0.0], [0, 1, 0]
        R = T[:3, :3]
        poses.append(look_at(R @ eye + T[:3, 3], R @ aim + T[:3, 3], R @ np.asarray(up, float)))
    return poses


def _time_frames(cam: SimCamera, poses: list[np.ndarray]) -> dict[str, list[float]]:
    cam.world.render_full(poses[0], cam.intrinsics)  # build the scene outside the timing
    out: dict[str, list[float]] = {"render": [], "sensor": [], "total": [], "raycast": []}
    for T in poses:
        t0 = time.perf_counter()
        r = cam.world.render_full(T, cam.intrinsics)
        t1 = time.perf_counter()
        cam.sensor.depth(r)
        cam.sensor.color(r)
        t2 = time.perf_counter()
        out["render"].append((t1 - t0) * 1e3)
        out["sensor"].append((t2 - t1) * 1e3)
        out["total"].append((t2 - t0) * 1e3)
        out["raycast"].append(cam.world.last_raycast_s * 1e3)
    return out


T_TOOL_CAMERA = make_pose(t=[0.0, 0.0, 0.06])  # the sim's mount (calibration.hand_eye)


def _reader(workcell: str, objects: tuple[str, ...], options: dict[str, dict]):
    """A function T -> (wall ms, CPU ms) of one SimCamera.read() from pose T in an object
    round with {"camera": ..., "arm": ...} options (an arm option: the camera follows a
    SimArm, moved to T first, outside the timing)."""
    cam = SimCamera(workcell=workcell, threads=1, seed=0, **options.get("camera", {}))
    cam.connect()
    cam.world.begin_pass("round", index=0)
    cam.world.place(list(objects), rng=np.random.default_rng(0))
    arm = None
    if options.get("arm"):
        arm = SimArm(**options["arm"])
        arm.connect()
        cam.follow(arm, T_TOOL_CAMERA)

    def read(T: np.ndarray) -> tuple[float, float]:
        if arm is None:
            cam.set_pose(T)
        else:
            arm.move_to(T @ invert(T_TOOL_CAMERA))
        t0, c0 = time.perf_counter(), time.process_time()
        cam.read()
        return (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3

    return read


def _time_conditions(workcell: str, objects: tuple[str, ...], poses: list[np.ndarray]):
    """Nominal and per-condition read() times, each condition's frame read right after the
    nominal one from the same pose, so its extra cost is a median of paired differences
    (a shared machine's speed drifts between minutes)."""
    nominal = _reader(workcell, objects, {})
    nominal(poses[0])  # builds the scene
    base: list[tuple[float, float]] = []
    out = {}
    for name, options in SENSOR_CONDITIONS.items():
        read = _reader(workcell, objects, options)
        read(poses[0])
        pairs = [(nominal(T), read(T)) for T in poses]
        base += [a for a, _ in pairs]
        out[name] = {
            "ms": float(np.median([b[0] for _, b in pairs])),
            "cpu_ms": float(np.median([b[1] for _, b in pairs])),
            "extra_ms": float(np.median([b[0] - a[0] for a, b in pairs])),
            "extra_cpu_ms": float(np.median([b[1] - a[1] for a, b in pairs])),
        }
    med = {
        "ms": float(np.median([a[0] for a in base])),
        "cpu_ms": float(np.median([a[1] for a in base])),
    }
    return med, out


def bench_sim_frames(
    frames: int = 30,
    workcell: str = "shelf_bin",
    objects: tuple[str, ...] = ("crayola_box",),
    reference_frames: int = 10,
    condition_frames: int | None = None,
) -> dict[str, Any]:
    """Median ms per frame for render (first-surface search + shading), sensor model and
    their total, on one core; plus the same for the reference path that ray casts every
    triangle of the workcell too (`analytic_workcell=False`), over `reference_frames`; and
    the whole read() per real-sensor condition and its extra cost over nominal (paired
    frames) over `condition_frames` (default min(frames, 10))."""
    prev_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        cams = {}
        for analytic in (True, False):
            cam = SimCamera(workcell=workcell, threads=1, seed=0, analytic_workcell=analytic)
            cam.world.begin_pass("round", index=0)
            cam.world.place(list(objects), rng=np.random.default_rng(0))
            cams[analytic] = cam
        poses = bench_viewpoints(cams[True], max(frames, 1))
        fast = _time_frames(cams[True], poses)
        ref = _time_frames(cams[False], poses[: max(reference_frames, 1)])
        n = max(1, min(frames, 10) if condition_frames is None else condition_frames)
        nominal, conditions = _time_conditions(workcell, objects, bench_viewpoints(cams[True], n))
    finally:
        cv2.setNumThreads(prev_threads)

    def med(t: dict[str, list[float]]) -> dict[str, float]:
        return {k: float(np.median(t[k])) for k in ("render", "sensor", "total")}

    return {
        "width": cams[True].intrinsics.width,
        "height": cams[True].intrinsics.height,
        "frames": len(poses),
        "workcell": workcell,
        "objects": list(objects),
        "triangles": int(cams[True].world.triangle_count),
        "threads": 1,
        "ms_per_frame": med(fast),
        # finding the first surface of every pixel (analytic workcell faces + RaycastingScene
        # for the objects), part of render
        "raycast_ms": float(np.median(fast["raycast"])),
        "ms_total_p90": float(np.percentile(fast["total"], 90)),
        "reference_all_triangles": {
            "frames": len(ref["total"]),
            "ms_per_frame": med(ref),
            "raycast_ms": float(np.median(ref["raycast"])),
        },
        "target_ms": 30.0,
        # SimCamera.read() (render + sensor model + the condition), medians over frames;
        # extra = median of (condition - nominal) over frames read from the same pose
        "read": {"frames": n, "nominal": nominal, "conditions": conditions},
    }
