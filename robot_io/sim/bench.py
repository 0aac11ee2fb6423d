"""`robolabel bench sim`: the cost of one simulated 640x480 RGB-D frame on one core.

Renders a shelf bin (or tote) with one object from viewpoints spread like the paper's grid
in front of the opening (robot_io may not import calibration, so the poses are made here
with `look_at`), ray casting with one thread and OpenCV limited to one thread.
"""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np

from robot_io.poses import look_at
from robot_io.sim.camera import SimCamera


def bench_viewpoints(camera: SimCamera, n: int) -> list[np.ndarray]:
    """n camera poses on a 3 x 5 grid in front of the workcell's opening, looking inside."""
    spec = camera.world.workcell
    T = spec.T_world_workcell
    w, d, h = spec.size
    poses = []
    for i in range(n):
        row, col = divmod(i % 15, 5)
        dx, dz = (col - 2) * 0.06, (1 - row) * 0.05
        if spec.kind == "shelf_bin":
            eye = [dx, -d / 2 - 0.38, h / 2 + 0.04 + dz]
            target = [dx * 0.3, 0.02, 0.04]
        else:
            eye = [dx * 2, -0.05 + dz, h + 0.55]
            target = [dx * 0.5, 0.0, 0.0]
        eye_w = T[:3, :3] @ eye + T[:3, 3]
        target_w = T[:3, :3] @ target + T[:3, 3]
        poses.append(look_at(eye_w, target_w))
    return poses


def bench_sim_frames(
    frames: int = 30, workcell: str = "shelf_bin", objects: tuple[str, ...] = ("crayola_box",)
) -> dict[str, Any]:
    """Median ms per frame for render (ray cast + shading), sensor model and their total."""
    prev_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        cam = SimCamera(workcell=workcell, threads=1, seed=0)
        cam.connect()
        cam.world.begin_pass("round")
        cam.world.place(list(objects), rng=np.random.default_rng(0))
        poses = bench_viewpoints(cam, max(frames, 1))
        cam.world.render_full(poses[0], cam.intrinsics)  # build the scene outside the timing
        render_ms, sensor_ms, total_ms = [], [], []
        for T in poses:
            t0 = time.perf_counter()
            r = cam.world.render_full(T, cam.intrinsics)
            t1 = time.perf_counter()
            cam.sensor.depth(r)
            cam.sensor.color(r)
            t2 = time.perf_counter()
            render_ms.append((t1 - t0) * 1e3)
            sensor_ms.append((t2 - t1) * 1e3)
            total_ms.append((t2 - t0) * 1e3)
    finally:
        cv2.setNumThreads(prev_threads)
    return {
        "width": cam.intrinsics.width,
        "height": cam.intrinsics.height,
        "frames": len(poses),
        "workcell": workcell,
        "objects": list(objects),
        "triangles": int(cam.world.triangle_count),
        "threads": 1,
        "ms_per_frame": {
            "render": float(np.median(render_ms)),
            "sensor": float(np.median(sensor_ms)),
            "total": float(np.median(total_ms)),
        },
        "ms_total_p90": float(np.percentile(total_ms, 90)),
        "target_ms": 30.0,
    }
