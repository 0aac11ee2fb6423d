"""`robolabel bench speed`: frames/s per core of the labeler, per stage and whole, beside the
straightforward reference implementation, on the same 640x480 frames of a PNG session.

Two fresh simulated shelf-bin sessions are collected: nominal (no background motion, so
ICP does not run, as in most real frames) and moved (the workcell shifted 2 cm in the
object rounds, bench accuracy's "background moved", where the 3D pipeline must re-align).
A child process pinned to one CPU (one OpenCV / OpenMP / BLAS thread) measures, frame
after frame, per frame in wall and CPU time:

- read:        the object frame's color and depth PNGs decoded (sha256 checked against the
               journal); background frames are decoded once per viewpoint and kept, as
               `robolabel label` does;
- the stages of label_frame (3D alignment, image registration, coarse pass, full-resolution
               crop, quality) from its own timers;
- whole label: read + label_frame;
- write:       mask.png, confidence.png and label.json staged and committed as the batch
               relabeler does (a DurableGroup of 8 frames, its commit shared by them);
- end to end:  read + label_frame + write;
- consensus:   the round consensus (labeler.consensus) of every whole round of the nominal
               session, on its views' masks and depth images in memory, as `robolabel label`
               runs it; its share of the round's labeling time (read + label_frame of its
               views), by wall clock and by CPU time: the median over the rounds, and by
               CPU each round's share, their mean and the largest; each round's consensus
               time is the median of CONSENSUS_RUNS runs (after one untimed run);
- reference:   `reference_frames` frames of each session (spread evenly over it) again, through the
               straightforward method in the same process: full-resolution ECC (one level,
               640 px), every pipeline at full resolution on the whole frame, and the
               distance of every frame point to the background model from a KD-tree query
               per frame (scipy cKDTree over the model points, built once), instead of the
               pyramid, the coarse-to-fine crop and the distance field. On a frame where
               the fast path's ICP ran, the reference aligns too, the straightforward way
               (ICP on every frame point at full resolution, where the fast path takes a
               half-resolution subsample; the same re-projection of the background frame
               along the correction). `ratio` compares it with the fast path on those same
               frames; `reference_agreement_iou` is the median IoU of its masks with the
               fast path's. Until stop 20 the reference did not align: on the moved
               session its masks met the truth at IoU 0.04 (median of 8 frames; aligned
               0.995, the fast path 0.994), a yardstick that labeled the moved background.

Each figure is the median over the frames (ms), shown as frames/s = 1000 / ms. `rows` has
one set of figures per condition: nominal, moved, and icp (the frames of both sessions
where ICP ran); the top-level figures are the nominal row's, as before.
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
MOVED_SHIFT_M = 0.02  # the moved-background session: bench accuracy's "background moved"


def speed_objects() -> list[str]:
    from robot_io.sim.objects import objects_in

    return [objects_in(c)[0] for c in SPEED_CATEGORIES]


def _pin_one_core() -> int:
    cpu = max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    import cv2

    cv2.setNumThreads(1)
    return cpu


def reference_label(
    frame: Any, background: Any, model: Any, tree: Any, config: Any, align: bool = False
) -> Any:
    """The straightforward labeler: full-resolution ECC, full-resolution pipelines on the
    whole frame, KD-tree distances per frame. align (the frames where the fast path's ICP
    ran): first the same alignment the straightforward way, ICP on every frame point at
    full resolution and the background frame re-projected along its correction (the same
    compensation and fill from the model: they have no faster form). Returns the fused mask."""
    import cv2

    from labeler.compensate import compensate_background, fill_from_model
    from labeler.depth_noise import measured_noise
    from labeler.fuse import fuse
    from labeler.pipeline2d import pipeline2d
    from labeler.pipeline3d import Aligned3D, camera_points, decide3d, run_icp, transform_points
    from labeler.registration import gray, register_ecc
    from labeler.roi import project_roi

    T_model_camera = model.T_workcell_world @ frame.T_world_camera
    cam, idx, z = camera_points(frame.depth, frame.intrinsics)
    T_corr, bg_color, bg_depth, unseen = np.eye(4), background.color, background.depth, None
    if align:
        T, _, failure = run_icp(transform_points(cam, T_model_camera), model, config.pipeline3d)
        T_corr = T if failure is None else T_corr
    moved = float(np.linalg.norm(T_corr[:3, 3]))
    if moved > config.fuse.moved_m:
        bg_color, bg_depth, unseen, hidden, _ = compensate_background(
            background, frame, model, T_corr
        )
        bg_color, bg_depth, unseen = fill_from_model(
            bg_color, bg_depth, unseen, frame, model, T_corr
        )
        unseen |= hidden
    T_model_camera = T_corr @ T_model_camera
    cfg2 = dataclasses.replace(config.pipeline2d, ecc_levels=[frame.intrinsics.width])
    warp, cc, ok, note = register_ecc(gray(frame.color), gray(bg_color), cfg2)
    pts = cv2.transform(cam, T_model_camera[:3].astype(np.float32)).reshape(-1, 3)
    clamp = model.field.clamp
    dist, _ = tree.query(pts, distance_upper_bound=clamp)
    dist = np.minimum(dist, clamp).astype(np.float32)
    q = cv2.transform(cam, (model.field.T_voxel_model @ T_model_camera)[:3].astype(np.float32))
    a = Aligned3D(frame.depth.shape, idx, z, q, dist, T_corr, {}, None, {})
    noise, noise_map = measured_noise(frame.depth, (bg_depth,), frame.intrinsics.fx, config)
    r3 = decide3d(a, model, config.pipeline3d, noise, noise_map=noise_map)
    reg = {"registered": ok, "ecc_cc": cc, "note": note}
    r2 = pipeline2d(
        frame.color, frame.depth, bg_color, bg_depth, config.pipeline2d, noise[1], warp,
        tolerance_px=config.pipeline2d.tolerance_px + (1 if unseen is not None else 0),
        registration=reg, noise_map=noise_map,
    )  # fmt: skip
    if unseen is not None:
        r2.silence(unseen)
    roi = project_roi(model, frame.T_world_camera, frame.intrinsics, T_corr)
    if roi is not None:
        r2.mask &= roi
    return fuse(r2, r3, roi, config.fuse, compensated=unseen is not None, moved=moved).mask


CONSENSUS_RUNS = 3  # runs of each round's consensus; its time is their median


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else 0.0


def _measure_session(
    session: str, frames: int, reference_frames: int, batch: int
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Every frame of one session through read + label_frame + write (the relabel's write:
    a DurableGroup committed every `batch` frames, its commit shared by the batch's
    frames), then the first `reference_frames` through the reference. Per frame: wall and
    CPU ms of each step. Returns the session's figures and the per-frame records."""
    from scipy.spatial import cKDTree

    from benchmarks.accuracy import iou_f
    from datasets.atomic import DurableGroup
    from datasets.session import Session
    from labeler.background import load_background_model
    from labeler.config import LabelerConfig, config_hash
    from labeler.label import label_frame
    from labeler.run import build_label, input_hashes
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
    out = Path(tempfile.mkdtemp(prefix="speed-run-", dir=session))
    group = DurableGroup(out)
    records: list[dict[str, Any]] = []
    open_batch: list[dict[str, Any]] = []

    def commit() -> None:
        t, c = time.perf_counter(), time.process_time()
        group.commit()
        wall, cpu = (time.perf_counter() - t) * 1000, (time.process_time() - c) * 1000
        for r in open_batch:  # the batch's commit, shared by its frames
            r["write_ms"] += wall / len(open_batch)
            r["write_cpu_ms"] += cpu / len(open_batch)
        open_batch.clear()

    from labeler.consensus import ConsensusView, round_consensus

    rounds: dict[str, list[tuple[Any, float, float]]] = {}  # pass -> (view, ms, cpu ms)
    # the reference runs on `reference_frames` frames spread evenly over the session (every
    # object and viewpoint, not only the first round's); their fast masks are kept beside
    picks = sorted({round(i * (len(captures) - 1) / max(reference_frames - 1, 1))
                    for i in range(min(reference_frames, len(captures)))})  # fmt: skip
    fast_masks: dict[int, Any] = {}
    for i, c in enumerate(captures):
        t0, c0 = time.perf_counter(), time.process_time()
        frame = s.read_frame(c)
        t1 = time.perf_counter()
        label = label_frame(frame, backgrounds[c.view], model, cfg)
        t2, c2 = time.perf_counter(), time.process_time()
        if i in picks:
            fast_masks[i] = label.mask
        if label.mask is not None:
            view = ConsensusView(
                label.mask > 0, frame.depth, backgrounds[c.view].depth, c.T_world_camera,
                1.0 if label.accepted else cfg.consensus.rejected_weight, label.accepted,
            )  # fmt: skip
            rounds.setdefault(c.pass_name, []).append((view, (t2 - t0) * 1000, (c2 - c0) * 1000))
        prov = {"config_hash": config_hash(cfg), "inputs": input_hashes(s, c, bgs)}
        build_label(s, c, label, out, prov, depth=frame.depth).write(group)  # as a relabel does
        t3, c3 = time.perf_counter(), time.process_time()
        r = {
            "read": (t1 - t0) * 1000,
            "label_frame": (t2 - t1) * 1000,
            "whole_ms": (t2 - t0) * 1000,
            "whole_cpu_ms": (c2 - c0) * 1000,
            "write_ms": (t3 - t2) * 1000,
            "write_cpu_ms": (c3 - c2) * 1000,
            "icp": bool(label.stats.get("pipeline3d", {}).get("icp_ran")),
        }
        for k in ("align3d", "register", "coarse", "fine", "quality"):
            r[k] = float(label.timing_ms.get(k, 0.0))
        records.append(r)
        open_batch.append(r)
        if len(open_batch) == batch:
            commit()
    if open_batch:
        commit()
    for r in records:
        r["end_to_end_ms"] = r["whole_ms"] + r["write_ms"]
        r["end_to_end_cpu_ms"] = r["whole_cpu_ms"] + r["write_cpu_ms"]
    for i in picks:
        c, r = captures[i], records[i]
        t0, c0 = time.perf_counter(), time.process_time()
        frame = s.read_frame(c)
        ref = reference_label(frame, backgrounds[c.view], model, tree, cfg, align=r["icp"])
        r["reference_ms"] = (time.perf_counter() - t0) * 1000
        r["reference_cpu_ms"] = (time.process_time() - c0) * 1000
        fast = fast_masks[i]
        r["reference_agreement"] = iou_f(None if fast is None else fast > 0, ref > 0)[0]
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    T_world_box = np.linalg.inv(model.T_workcell_world)
    cons, cons_cpu, share, share_cpu, views = [], [], [], [], []
    # whole rounds only (--frames may cut the last); one untimed run first (the first call
    # builds the rays cache and pages the code in), then each round's time is the median
    # of CONSENSUS_RUNS runs
    whole = [members for p, members in rounds.items() if len(members) >= len(s.captures(p))]

    def consensus_of(members: list[tuple[Any, float, float]]) -> None:
        views_ = [m[0] for m in members]
        round_consensus(views_, s.intrinsics, T_world_box, model.keep_box, cfg.consensus)

    if whole:
        consensus_of(whole[0])  # untimed
    for members in whole:
        runs = []
        for _ in range(CONSENSUS_RUNS):
            t0, c0 = time.perf_counter(), time.process_time()
            consensus_of(members)
            runs.append(((time.perf_counter() - t0) * 1000, (time.process_time() - c0) * 1000))
        cons.append(_median([r[0] for r in runs]))
        cons_cpu.append(_median([r[1] for r in runs]))
        share.append(cons[-1] / sum(m[1] for m in members))
        share_cpu.append(cons_cpu[-1] / sum(m[2] for m in members))
        views.append(len(members))
    info = {
        "consensus_rounds": len(cons),
        "consensus_views_per_round": int(np.median(views)) if views else 0,
        "consensus_round_ms": _median(cons) if cons else None,
        "consensus_round_cpu_ms": _median(cons_cpu) if cons else None,
        "consensus_share": _median(share) if share else None,
        "consensus_share_cpu": _median(share_cpu) if share else None,
        # each round's CPU share (the median above is over these), their mean and the most
        "consensus_round_shares_cpu": [round(x, 4) for x in share_cpu],
        "consensus_share_cpu_mean": float(np.mean(share_cpu)) if share else None,
        "consensus_share_cpu_max": float(np.max(share_cpu)) if share else None,
        "width": int(s.intrinsics.width),
        "height": int(s.intrinsics.height),
        "model_points": int(len(model.points)),
        "model_build_s": round(model_s, 2),
        "kdtree_build_s": round(tree_s, 3),
        "background_read_ms": _median(bg_ms),
    }
    return info, records


STAGES = ("read", "align3d", "register", "coarse", "fine", "quality", "label_frame")


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians of a set of frames (one condition), and the reference beside the fast path
    on the same frames: `ratio` = median reference / median whole label over the frames
    the reference ran on."""
    med = lambda key, rs=records: _median([r[key] for r in rs if key in r])  # noqa: E731
    same = [r for r in records if "reference_ms" in r]
    row = {
        "frames": len(records),
        "icp_frames": sum(r["icp"] for r in records),
        "stages_ms": {k: med(k) for k in STAGES},
        "whole_ms": med("whole_ms"),
        "whole_cpu_ms": med("whole_cpu_ms"),
        "write_ms": med("write_ms"),
        "write_cpu_ms": med("write_cpu_ms"),
        "end_to_end_ms": med("end_to_end_ms"),
        "end_to_end_cpu_ms": med("end_to_end_cpu_ms"),
        "reference_frames": len(same),
        "reference_ms": med("reference_ms", same),
        "reference_cpu_ms": med("reference_cpu_ms", same),
        "whole_ms_on_reference_frames": med("whole_ms", same),
        "whole_cpu_ms_on_reference_frames": med("whole_cpu_ms", same),
        # the reference frames it aligned (ICP and the re-projected background), and the
        # IoU of its masks with the fast path's: the two do the same job
        "reference_aligned_frames": sum(r["icp"] for r in same),
        "reference_agreement_iou": med("reference_agreement", same),
    }
    for key in ("whole", "end_to_end"):
        row[f"{key}_fps"] = 1000.0 / row[f"{key}_ms"] if row[f"{key}_ms"] else 0.0
        row[f"{key}_cpu_fps"] = 1000.0 / row[f"{key}_cpu_ms"] if row[f"{key}_cpu_ms"] else 0.0
    fast = row["whole_ms_on_reference_frames"]
    row["ratio"] = row["reference_ms"] / fast if fast else 0.0
    fast_cpu = row["whole_cpu_ms_on_reference_frames"]
    row["ratio_cpu"] = row["reference_cpu_ms"] / fast_cpu if fast_cpu else 0.0
    return row


def child_speed(
    session: str,
    frames: int,
    reference_frames: int,
    moved_session: str | None = None,
    moved_frames: int = 0,
    batch: int = 8,
) -> dict[str, Any]:
    """The measurement, in a fresh process pinned to one CPU: the nominal session's figures
    at the top level (as before), and `rows` per condition: nominal, moved (the second
    session, background shifted) and icp (the frames of both where ICP ran)."""
    cpu = _pin_one_core()
    info, nominal = _measure_session(session, frames, reference_frames, batch)
    moved: list[dict[str, Any]] = []
    if moved_session and moved_frames > 0:
        _, moved = _measure_session(moved_session, moved_frames, reference_frames, batch)
    rows = {"nominal": summarize(nominal)}
    if moved:
        rows["moved"] = summarize(moved)
    icp = [r for r in nominal + moved if r["icp"]]
    if icp:
        rows["icp"] = summarize(icp)
    top = rows["nominal"]
    return {
        "cpu": cpu,
        "frames": top["frames"],
        "reference_frames": top["reference_frames"],
        **info,
        "stages_ms": top["stages_ms"],
        "whole_ms": top["whole_ms"],
        "whole_mean_ms": float(np.mean([r["whole_ms"] for r in nominal])),
        "whole_cpu_ms": top["whole_cpu_ms"],  # CPU time: what a busy machine keeps
        "write_ms": top["write_ms"],
        "write_cpu_ms": top["write_cpu_ms"],
        "end_to_end_ms": top["end_to_end_ms"],
        "end_to_end_cpu_ms": top["end_to_end_cpu_ms"],
        "reference_ms": top["reference_ms"],
        "reference_cpu_ms": top["reference_cpu_ms"],
        "icp_frames": sum(r["icp"] for r in nominal),
        "rows": rows,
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
    frames: int = 60,
    reference_frames: int = 12,
    seed: int = 0,
    workdir: Path | None = None,
    moved_frames: int | None = None,
) -> dict[str, Any]:
    """Collect a nominal and a background-moved session, measure in a pinned child, return
    the figures (see module doc). moved_frames: frames of the moved session (default half
    of `frames`; 0 leaves it out)."""
    from collector.runner import collect_sim_session

    objects = speed_objects()
    grid, views = ("full", 15) if frames > 20 else ("five", 5)  # small runs (tests): 5 views
    moved_frames = max(1, frames // 2) if moved_frames is None else moved_frames
    with tempfile.TemporaryDirectory(prefix="robolabel-speed-", dir=workdir) as tmp:
        session = Path(tmp) / "session"
        moved = Path(tmp) / "moved"
        t = time.perf_counter()
        rounds = max(1, -(-frames // (views * len(objects))))
        collect_sim_session(session, objects=objects, rounds=rounds, grid=grid, seed=seed)
        if moved_frames:
            rounds = max(1, -(-moved_frames // (views * len(objects))))
            collect_sim_session(
                moved, objects=objects, rounds=rounds, grid=grid, seed=seed + 1,
                camera_options={"background_shift_m": MOVED_SHIFT_M},
            )  # fmt: skip
        collect_s = time.perf_counter() - t
        r = _run_child(
            session=str(session), frames=frames, reference_frames=reference_frames,
            moved_session=str(moved) if moved_frames else None, moved_frames=moved_frames,
        )  # fmt: skip
    r["collect_s"] = round(collect_s, 1)
    r["fps"] = {k: 1000.0 / v for k, v in r["stages_ms"].items() if v > 0}
    r["whole_fps"] = 1000.0 / r["whole_ms"]
    r["end_to_end_fps"] = 1000.0 / r["end_to_end_ms"]
    r["reference_fps"] = 1000.0 / r["reference_ms"]
    r["ratio"] = r["rows"]["nominal"]["ratio"]  # reference / fast path on the same frames
    rows = r["rows"].values()
    r["targets"] = {
        "whole >= 40 fps per core": r["whole_fps"] >= 40.0,
        "whole >= 8x reference": r["ratio"] >= 8.0,
        "whole >= 60 fps per core, every row": all(x["whole_fps"] >= 60.0 for x in rows),
        "end_to_end >= 45 fps per core, every row": all(x["end_to_end_fps"] >= 45.0 for x in rows),
        "ratio >= 8x on the same frames, every row": all(x["ratio"] >= 8.0 for x in rows),
    }
    if r.get("consensus_share_cpu") is not None:
        r["targets"]["consensus <= 20% of a round's labeling (CPU)"] = (
            r["consensus_share_cpu"] <= 0.20
        )
        r["targets"]["consensus <= 20% of every round's labeling (CPU)"] = (
            r["consensus_share_cpu_max"] <= 0.20
        )
    return r
