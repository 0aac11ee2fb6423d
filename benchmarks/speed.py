"""`robolabel bench speed`: frames/s per core of the labeler, per stage and whole, beside the
straightforward reference implementation, on the same 640x480 frames of a PNG session.

A fresh simulated shelf-bin session (nominal conditions: no background motion, so ICP does
not run, as in most real frames) is collected, then a child process pinned to one CPU (one
OpenCV / OpenMP / BLAS thread) measures, frame after frame:

- read:        the object frame's color and depth PNGs decoded (sha256 checked against the
               journal); background frames are decoded once per viewpoint and kept, as
               `robolabel label` does;
- the stages of label_frame (3D alignment, image registration, coarse pass, full-resolution
               crop, quality) from its own timers;
- whole label: read + label_frame, wall clock;
- write:       mask.png, confidence.png and label.json written atomically (fsync), reported
               apart (it depends on the disk, not on the core);
- consensus:   the round consensus (labeler.consensus) of every round whose views were all
               labeled, on their masks and depth images in memory, as `robolabel label` runs
               it; its share of the round's labeling time (read + label_frame of its views);
- reference:   the same frames through the straightforward method in the same process:
               full-resolution ECC (one level, 640 px), every pipeline at full resolution on
               the whole frame, and the distance of every frame point to the background model
               from a KD-tree query per frame (scipy cKDTree over the model points, built once),
               instead of the pyramid, the coarse-to-fine crop and the distance field.

Each figure is the median over the frames (ms), shown as frames/s = 1000 / ms.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

SPEED_CATEGORIES = ("textured", "dark_specular", "thin", "small")  # one object of each


def speed_objects() -> list[str]:
    from robot_io.sim.objects import objects_in

    return [objects_in(c)[0] for c in SPEED_CATEGORIES]


def _pin_one_core() -> int:
    cpu = max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    import cv2

    cv2.setNumThreads(1)
    return cpu


def reference_label(frame: Any, background: Any, model: Any, tree: Any, config: Any) -> Any:
    """The straightforward labeler: full-resolution ECC, full-resolution pipelines on the
    whole frame, KD-tree distances per frame. Returns the fused mask."""
    from labeler.fuse import fuse
    from labeler.label import _noise
    from labeler.pipeline2d import gray, measure_depth_noise, pipeline2d, register_ecc
    from labeler.pipeline3d import Aligned3D, camera_points, decide3d
    from labeler.roi import project_roi

    cfg2 = dataclasses.replace(config.pipeline2d, ecc_levels=[frame.intrinsics.width])
    warp, cc, ok, note = register_ecc(gray(frame.color), gray(background.color), cfg2)
    T_model_camera = model.T_workcell_world @ frame.T_world_camera
    cam, idx, z = camera_points(frame.depth, frame.intrinsics)
    import cv2

    pts = cv2.transform(cam, T_model_camera[:3].astype(np.float32)).reshape(-1, 3)
    clamp = model.field.clamp
    dist, _ = tree.query(pts, distance_upper_bound=clamp)
    dist = np.minimum(dist, clamp).astype(np.float32)
    q = cv2.transform(cam, (model.field.T_voxel_model @ T_model_camera)[:3].astype(np.float32))
    a = Aligned3D(frame.depth.shape, idx, z, q, dist, np.eye(4), {}, None, {})
    b, n = measure_depth_noise(frame.depth, background.depth)
    noise = _noise(config, b if n >= 200 and b > 0 else None)
    r3 = decide3d(a, model, config.pipeline3d, noise)
    reg = {"registered": ok, "ecc_cc": cc, "note": note}
    r2 = pipeline2d(
        frame.color, frame.depth, background.color, background.depth, config.pipeline2d,
        noise[1], warp, registration=reg,
    )  # fmt: skip
    roi = project_roi(model, frame.T_world_camera, frame.intrinsics, np.eye(4))
    return fuse(r2, r3, roi, config.fuse).mask


def child_speed(session: str, frames: int, reference_frames: int) -> dict[str, Any]:
    """The measurement, in a fresh process pinned to one CPU."""
    cpu = _pin_one_core()
    from scipy.spatial import cKDTree

    from datasets.session import Session
    from labeler.background import load_background_model
    from labeler.config import LabelerConfig, config_hash
    from labeler.label import label_frame
    from labeler.run import input_hashes, write_label
    from labeler.session_backgrounds import SessionBackgrounds

    s = Session.open(Path(session))
    cfg = LabelerConfig()
    t = time.perf_counter()
    model = load_background_model(s, cfg, use_cache=False)
    bgs = SessionBackgrounds(s, cfg, model=model)
    model_s = time.perf_counter() - t
    t = time.perf_counter()
    tree = cKDTree(model.points)
    tree_s = time.perf_counter() - t
    captures = s.object_captures()[:frames]
    backgrounds: dict[int, Any] = {}
    bg_ms = []
    for c in captures:  # decoded once per viewpoint, as label_session does
        if c.view not in backgrounds:
            t = time.perf_counter()
            backgrounds[c.view] = s.read_frame(s.background(c.view))
            bg_ms.append((time.perf_counter() - t) * 1000)
    label_frame(s.read_frame(captures[0]), backgrounds[captures[0].view], model, cfg)  # warm
    stages: dict[str, list[float]] = {}
    whole, whole_cpu, write, icp = [], [], [], 0
    from labeler.consensus import ConsensusView, round_consensus

    rounds: dict[str, list[tuple[Any, float, float]]] = {}  # pass -> (view, ms, cpu ms)
    per_round = [len(s.captures(p)) for p in {c.pass_name for c in captures}]
    out = Path(tempfile.mkdtemp(prefix="speed-run-", dir=session))
    for c in captures:
        t0, c0 = time.perf_counter(), time.process_time()
        frame = s.read_frame(c)
        t1 = time.perf_counter()
        label = label_frame(frame, backgrounds[c.view], model, cfg)
        t2, c2 = time.perf_counter(), time.process_time()
        whole_cpu.append((c2 - c0) * 1000)
        stages.setdefault("read", []).append((t1 - t0) * 1000)
        for k in ("align3d", "register", "coarse", "fine", "quality"):
            stages.setdefault(k, []).append(float(label.timing_ms.get(k, 0.0)))
        stages.setdefault("label_frame", []).append((t2 - t1) * 1000)
        whole.append((t2 - t0) * 1000)
        icp += bool(label.stats.get("pipeline3d", {}).get("icp_ran"))
        if label.mask is not None:
            view = ConsensusView(
                label.mask > 0, frame.depth, backgrounds[c.view].depth, c.T_world_camera,
                1.0 if label.accepted else cfg.consensus.rejected_weight, label.accepted,
            )  # fmt: skip
            rounds.setdefault(c.pass_name, []).append((view, whole[-1], whole_cpu[-1]))
        prov = {"config_hash": config_hash(cfg), "inputs": input_hashes(s, c, bgs)}
        t3 = time.perf_counter()
        write_label(s, c, label, out, prov)
        write.append((time.perf_counter() - t3) * 1000)
    T_world_box = np.linalg.inv(model.T_workcell_world)
    cons, cons_cpu, share, share_cpu = [], [], [], []
    for pass_name, members in rounds.items():
        if len(members) < len(s.captures(pass_name)):
            continue  # a round cut by --frames: not whole
        t0, c0 = time.perf_counter(), time.process_time()
        round_consensus(
            [m[0] for m in members], s.intrinsics, T_world_box, model.keep_box, cfg.consensus
        )
        cons.append((time.perf_counter() - t0) * 1000)
        cons_cpu.append((time.process_time() - c0) * 1000)
        share.append(cons[-1] / sum(m[1] for m in members))
        share_cpu.append(cons_cpu[-1] / sum(m[2] for m in members))
    ref, ref_cpu = [], []
    for c in captures[:reference_frames]:
        t0, c0 = time.perf_counter(), time.process_time()
        frame = s.read_frame(c)
        reference_label(frame, backgrounds[c.view], model, tree, cfg)
        ref.append((time.perf_counter() - t0) * 1000)
        ref_cpu.append((time.process_time() - c0) * 1000)
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    med = {k: float(np.median(v)) for k, v in stages.items()}
    return {
        "cpu": cpu,
        "frames": len(captures),
        "reference_frames": len(ref),
        "width": int(s.intrinsics.width),
        "height": int(s.intrinsics.height),
        "model_points": int(len(model.points)),
        "model_build_s": round(model_s, 2),
        "kdtree_build_s": round(tree_s, 3),
        "background_read_ms": float(np.median(bg_ms)),
        "stages_ms": med,
        "whole_ms": float(np.median(whole)),
        "whole_mean_ms": float(np.mean(whole)),
        "whole_cpu_ms": float(np.median(whole_cpu)),  # CPU time: what a busy machine keeps
        "write_ms": float(np.median(write)),
        "reference_ms": float(np.median(ref)),
        "reference_cpu_ms": float(np.median(ref_cpu)),
        "icp_frames": icp,
        "consensus_rounds": len(cons),
        "consensus_views_per_round": int(np.median(per_round)) if per_round else 0,
        "consensus_round_ms": float(np.median(cons)) if cons else None,
        "consensus_round_cpu_ms": float(np.median(cons_cpu)) if cons else None,
        "consensus_share": float(np.median(share)) if share else None,
        "consensus_share_cpu": float(np.median(share_cpu)) if share else None,
        "load_average": list(os.getloadavg()),
    }


def _run_child(**kwargs: Any) -> dict[str, Any]:
    code = (
        "import json, sys; from benchmarks.speed import child_speed; "
        "print(json.dumps(child_speed(**json.loads(sys.argv[1]))))"
    )
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "NUMEXPR_NUM_THREADS": "1",
    }
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run(
        [sys.executable, "-c", code, json.dumps(kwargs)],
        capture_output=True, text=True, env=env, cwd=root, check=False,
    )  # fmt: skip
    if proc.returncode != 0:
        raise RuntimeError(f"speed child failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_speed(
    frames: int = 60, reference_frames: int = 12, seed: int = 0, workdir: Path | None = None
) -> dict[str, Any]:
    """Collect a session, measure in a pinned child, return the figures (see module doc)."""
    from collector.runner import collect_sim_session

    objects = speed_objects()
    grid, views = ("full", 15) if frames > 20 else ("five", 5)  # small runs (tests): 5 views
    rounds = max(1, -(-frames // (views * len(objects))))
    with tempfile.TemporaryDirectory(prefix="robolabel-speed-", dir=workdir) as tmp:
        session = Path(tmp) / "session"
        t = time.perf_counter()
        collect_sim_session(session, objects=objects, rounds=rounds, grid=grid, seed=seed)
        collect_s = time.perf_counter() - t
        r = _run_child(session=str(session), frames=frames, reference_frames=reference_frames)
    r["collect_s"] = round(collect_s, 1)
    r["fps"] = {k: 1000.0 / v for k, v in r["stages_ms"].items() if v > 0}
    r["whole_fps"] = 1000.0 / r["whole_ms"]
    r["reference_fps"] = 1000.0 / r["reference_ms"]
    r["ratio"] = r["reference_ms"] / r["whole_ms"]
    r["targets"] = {
        "whole >= 40 fps per core": r["whole_fps"] >= 40.0,
        "whole >= 8x reference": r["ratio"] >= 8.0,
    }
    if r.get("consensus_share_cpu") is not None:
        r["targets"]["consensus <= 20% of a round's labeling (CPU)"] = (
            r["consensus_share_cpu"] <= 0.20
        )
    return r
