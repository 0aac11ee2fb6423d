"""`robolabel bench export`: export throughput per format on one core, and peak memory.

Input: a synthetic labeled session (written here, following the labels-run contract) of
640x480 frames whose color has smooth structure plus sensor-like noise, depth in 0.1 mm
units with holes, masks with two objects. Each measurement runs in a fresh child process
pinned to one CPU (sched_setaffinity, one OpenCV thread), so its peak RSS is its own:

- fps:        frames/s of the whole export (read + check the session files, decode where the
              format stores pixels, encode, write shards), what `robolabel export` achieves.
- write_fps:  frames/s of the format's writer alone, on frames already in memory (the
              exporter's own cost; the session's PNG decode is excluded).
- peak RSS of the export for two archive sizes: it must not grow with the frame count.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from datasets.atomic import atomic_write_json, write_png
from datasets.session import BACKGROUND, Session, round_pass
from robot_io.poses import make_pose
from robot_io.types import Intrinsics, RGBDFrame

FORMATS = ("hdf5", "webdataset", "bop", "coco")


def synthetic_image(rng: np.random.Generator, width: int, height: int, boxes: list[tuple]) -> tuple:
    """(color uint8 RGB, depth float32 m, mask uint8) with `boxes` = [(x0, y0, x1, y1), ...]
    as objects 1, 2, ... in front of a slanted background."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    base = np.stack(
        [u / width * 180 + 40, v / height * 160 + 50, (u + v) / (width + height) * 120 + 60], -1
    )
    color = base + rng.normal(0.0, 3.0, (height, width, 3))
    depth = (0.8 + 0.1 * v / height).astype(np.float32)
    mask = np.zeros((height, width), np.uint8)
    for k, (x0, y0, x1, y1) in enumerate(boxes, start=1):
        mask[y0:y1, x0:x1] = k
        color[y0:y1, x0:x1] = rng.integers(30, 220, 3) + rng.normal(0.0, 3.0, (y1 - y0, x1 - x0, 3))
        depth[y0:y1, x0:x1] = 0.6 + 0.05 * k
    depth += rng.normal(0.0, 0.001, depth.shape).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0.0  # holes
    return np.clip(color, 0, 255).astype(np.uint8), depth.astype(np.float32), mask


def write_labels_run(
    session: Session,
    masks: dict[tuple[str, int], np.ndarray],
    run: str = "run-a",
    quality: Any = None,
    rejected: set[tuple[str, int]] | None = None,
    confidence: bool = True,
) -> Path:
    """Write a labels run following the labels-run contract: for each (pass, view) in
    `masks` a mask.png, a confidence.png and, last, label.json with the round's objects
    (mask value k = k-th object of round.json). `quality(pass, view)` gives each frame's
    quality (default 0.9); frames in `rejected` are rejected (their mask is still written)."""
    run_dir = session.labels_root() / run
    atomic_write_json(
        run_dir / "run.json",
        {
            "run": run,
            "labeler_version": "0.1.0",
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "config": {},
            "config_hash": "0" * 64,
            "background_model": {},
        },
    )
    rejected = rejected or set()
    for (pass_name, view), mask in masks.items():
        names = [o["name"] for o in session.round_info(pass_name)["objects"]]
        d = run_dir / pass_name / f"view-{view:02d}"
        write_png(d / "mask.png", mask)
        if confidence:
            write_png(d / "confidence.png", np.where(mask > 0, 200, 240).astype(np.uint8))
        q = 0.9 if quality is None else float(quality(pass_name, view))
        accepted = (pass_name, view) not in rejected
        atomic_write_json(
            d / "label.json",
            {
                "pass": pass_name,
                "view": view,
                "accepted": accepted,
                "quality": q,
                "reason": None if accepted else "synthetic rejection",
                "objects": [
                    {"value": k, "name": n, "pixels": int((mask == k).sum())}
                    for k, n in enumerate(names, start=1)
                ],
                "stats": {},
                "provenance": {"labeler_version": "0.1.0", "config_hash": "0" * 64, "inputs": {}},
                "timing_ms": {},
            },
        )
    return run_dir


def write_synthetic_session(
    out: Path,
    rounds: int = 2,
    views: int = 3,
    width: int = 64,
    height: int = 48,
    objects: tuple[str, ...] = ("box", "bottle"),
    run: str = "run-a",
    seed: int = 0,
    quality: Any = None,
    rejected: set[tuple[str, int]] | None = None,
    background: bool = True,
    confidence: bool = True,
) -> Path:
    """A session with a background pass, `rounds` rounds of `views` views and a labels run
    `run` with one mask per frame (objects[k-1] = mask value k); see write_labels_run."""
    rng = np.random.default_rng(seed)
    K = Intrinsics(width, height, 0.9 * width, 0.9 * width, width / 2 - 0.5, height / 2 - 0.5)
    poses = {v: make_pose(t=[0.1 * v, 0.02 * v, 0.5]) for v in range(views)}
    meta = {
        "workcell": {
            "kind": "shelf_bin",
            "id": "bin_B",
            "size": [0.27, 0.43, 0.22],
            "T_world_workcell": np.eye(4).tolist(),
        },
        "camera": {
            "model": "synthetic",
            "serial": "0",
            "width": width,
            "height": height,
            "K": K.K.tolist(),
        },
        "T_tool_camera": np.eye(4).tolist(),
        "grid": {
            "name": "synthetic",
            "viewpoints": [{"id": v, "T_world_camera": poses[v].tolist()} for v in range(views)],
        },
        "objects": list(objects),
    }
    s = Session.create(Path(out), meta)
    if background:
        for v in range(views):
            c, d, _ = synthetic_image(rng, width, height, [])
            s.write_capture(BACKGROUND, v, RGBDFrame(c, d, K, poses[v]), poses[v])
    masks = {}
    for r in range(rounds):
        pass_name = round_pass(r)
        s.write_round(pass_name, [{"name": n} for n in objects])
        for v in range(views):
            boxes = []
            for k in range(len(objects)):
                x0 = int(rng.integers(0, width * 3 // 4))
                y0 = int(rng.integers(0, height * 3 // 4))
                boxes.append(
                    (x0, y0, min(width, x0 + width // 5 + k), min(height, y0 + height // 5 + k))
                )
            c, d, masks[(pass_name, v)] = synthetic_image(rng, width, height, boxes)
            s.write_capture(pass_name, v, RGBDFrame(c, d, K, poses[v]), poses[v])
    write_labels_run(s, masks, run, quality, rejected, confidence)
    return Path(out)
