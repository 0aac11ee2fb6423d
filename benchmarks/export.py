"""`robolabel bench export`: export throughput per format on one core, and peak memory.

Input: the real APC 2016 sample scene shipped in tests/data/apc2016 (15 frames of 640x480,
imported as a session, labeled with the sample's segm/ masks as a stand-in labels run), its
round copied to make larger archives; without the sample, a synthetic labeled session of
640x480 frames (smooth structure plus sensor-like noise, depth with holes, two objects).
Each measurement runs in a fresh child process pinned to one CPU (sched_setaffinity, one
OpenCV thread), after a filesystem flush (os.sync: the export's closing sync then waits for
its own files only), so its timing is one core's and its peak RSS is its own:

- fps:        frames/s of the whole export (read + check the session files, decode where the
              format stores pixels, encode, write shards): what `robolabel export` achieves.
              Every rate is the median of --runs runs, the formats taken in turn each
              round (one run moved by 20 % from one to the next here); fps_runs lists them.
              hdf5 runs in its default png layout (the session's PNG bytes copied, no pixel
              work) and as "hdf5 array" (decoded pixels, LZF; "rgb=none": rgb unfiltered).
- write_fps:  frames/s of the format's writer alone, on frames already in memory (encoding,
              compression, RLE, file writes; the session's PNG reads and decodes excluded),
              in a process whose malloc keeps freed memory as an export's does.
- cpu_fps, write_cpu_fps: the same per second of the child's CPU time (time.process_time),
              which other load on the machine changes far less than the wall-clock rates.
- memory:     peak RSS during the export (the peak is reset after the imports, so it is the
              export's) and export_mb = peak - RSS after imports, for the small and the large
              archive in one session, and the large one as many small sessions: the export's
              memory must not grow with the frame count. (A Session holds its own journal,
              ~2 KB per capture, so the one-session case may grow by that much.)
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from datasets.atomic import atomic_write_bytes, atomic_write_json
from datasets.labels import VALID_DEPTH, valid_depth_record
from datasets.png import encode_png, write_png
from datasets.session import BACKGROUND, Session, round_pass
from robot_io.poses import make_pose
from robot_io.types import Intrinsics, RGBDFrame

FORMATS = ("hdf5", "webdataset", "bop", "coco")
FORMAT_TARGET_FPS = {"bop": 200, "coco": 300, "hdf5": 300, "webdataset": 300}  # export fps
# hdf5 runs besides the default (layout png): the array layout, with LZF rgb and with none.
HDF5_VARIANTS = {
    "hdf5 array": {"layout": "array"},
    "hdf5 array rgb=none": {"layout": "array", "rgb_compression": "none"},
}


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
        mask_png = encode_png(mask)
        atomic_write_bytes(d / "mask.png", mask_png)
        depth = session.read_frame(session.get(pass_name, view), verify=False).depth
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
                VALID_DEPTH: valid_depth_record(mask_png, mask, depth),  # as the labeler writes it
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
    gt: bool = False,
) -> Path:
    """A session with a background pass, `rounds` rounds of `views` views and a labels run
    `run` with one mask per frame (objects[k-1] = mask value k); see write_labels_run.
    gt: also journal each object frame's mask as its ground truth (gt/), as the simulator does."""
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
            truth = {"mask": masks[(pass_name, v)]} if gt else None
            frame = RGBDFrame(c, d, K, poses[v], ground_truth=truth)
            s.write_capture(pass_name, v, frame, poses[v])
    write_labels_run(s, masks, run, quality, rejected, confidence)
    return Path(out)


def replicate_rounds(session_path: Path, rounds: int) -> None:
    """Grow a session to `rounds` object rounds by copying round-000 (captures, round.json,
    labels, journal lines): a large archive for the memory measurement, written fast."""
    s = Session.open(session_path)
    base = s.captures(round_pass(0))
    runs = s.label_runs()
    lines = []
    for r in range(1, rounds):
        p = round_pass(r)
        if s.has(p, base[0].view):
            continue
        shutil.copytree(session_path / "rounds" / round_pass(0), session_path / "rounds" / p)
        for run in runs:
            src = session_path / "labels" / run / round_pass(0)
            dst = session_path / "labels" / run / p
            shutil.copytree(src, dst)
            for label in dst.glob("view-*/label.json"):
                d = json.loads(label.read_text())
                d["pass"] = p
                label.write_text(json.dumps(d))
        for c in base:
            d = c.to_json()
            d["pass"] = p
            d["files"] = {k: v.replace(f"/{round_pass(0)}/", f"/{p}/") for k, v in c.files.items()}
            lines.append(json.dumps(d, separators=(",", ":")) + "\n")
    with open(session_path / "journal.jsonl", "a") as f:
        f.writelines(lines)


class _CachedSample:
    """A Sample whose reads are served from memory: what a writer costs by itself."""

    READS = ("color_png", "depth_png", "mask_png", "confidence_png", "color", "depth_units",
             "mask", "confidence", "meta", "round_objects", "full_masks",
             "valid_depth_pixels")  # fmt: skip

    def __init__(self, sample: Any):
        self.__dict__.update(sample.__dict__)
        self._data = {name: getattr(sample, name)() for name in self.READS}

    def __getattribute__(self, name: str) -> Any:
        if name in _CachedSample.READS:
            data = object.__getattribute__(self, "_data")
            return lambda: data[name]
        return object.__getattribute__(self, name)


APC_SCENE = Path(__file__).resolve().parents[1] / "tests" / "data" / "apc2016" / "scene-0000"


def bench_session(out: Path, width: int = 640, height: int = 480) -> str:
    """The bench's one-round labeled session: the real APC sample when it is there (and the
    size is 640x480), else synthetic. Returns a description of the input."""
    if (APC_SCENE / "cam.info.txt").is_file() and (width, height) == (640, 480):
        import cv2

        from datasets.importers.apc2016 import import_scene

        s = Session.open(import_scene(APC_SCENE, out, find_empty=False))
        masks = {}
        for c in s.captures(round_pass(0)):
            frame = s.meta["source"]["frames"][str(c.view)]
            segm = cv2.imread(str(APC_SCENE / "segm" / f"{frame}.segm.png"), cv2.IMREAD_UNCHANGED)
            m = np.zeros(segm.shape, np.uint8)
            for k, value in enumerate(sorted(set(np.unique(segm).tolist()) - {0}), start=1):
                m[segm == value] = min(k, len(s.round_info(round_pass(0))["objects"]))
            masks[c.key] = m
        write_labels_run(s, masks)
        return f"real APC 2016 scene-0000 ({len(masks)} frames, 640x480), round copied"
    write_synthetic_session(out, rounds=1, views=15, width=width, height=height, background=False)
    return f"synthetic ({width}x{height}, 15 frames), round copied"


def _status_mb(field: str) -> float:
    """VmRSS (current) or VmHWM (peak) of this process from /proc/self/status, in MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _reset_peak_rss() -> bool:
    """Reset this process's peak RSS (VmHWM) to its current RSS (Linux clear_refs 5), so the
    peak measured afterwards is the export's, not the imports'."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _pin_one_core() -> int:
    cpu = max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    import cv2

    cv2.setNumThreads(1)
    return cpu


def child_export(
    session: str, fmt: str, out: str, shard_size: int, format_options: dict | None = None
) -> dict[str, Any]:
    """One export in this (fresh) process: frames/s and this process's peak RSS."""
    cpu = _pin_one_core()
    from datasets.exporters import ExportOptions, export
    from datasets.exporters import get_exporter as _get

    _get(fmt)  # import the writer (and h5py, pycocotools ...) before the baseline
    reset = _reset_peak_rss()
    baseline = _status_mb("VmRSS")
    t0, c0 = time.perf_counter(), time.process_time()
    options = ExportOptions(shard_size=shard_size, format_options=format_options or {})
    result = export([Path(session)], fmt, Path(out), options)
    dt, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    size = sum(p.stat().st_size for p in Path(out).rglob("*") if p.is_file())
    return {
        "cpu": cpu,
        "frames": result.frames,
        "seconds": dt,
        "fps": result.frames / dt,
        "cpu_fps": result.frames / max(cpu_s, 1e-9),  # per CPU second: what load keeps
        "bytes_per_frame": size / max(result.frames, 1),
        "peak_rss_mb": _status_mb("VmHWM")
        if reset
        else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "baseline_rss_mb": baseline,
    }


def child_write(
    session: str,
    fmt: str,
    out: str,
    frames: int,
    distinct: int = 15,
    format_options: dict | None = None,
) -> dict[str, Any]:
    """The writer alone: `frames` writes of `distinct` samples held in memory (prepare +
    write, i.e. encoding, compression, RLE and file writes; no session reads)."""
    cpu = _pin_one_core()
    from datasets.exporters import ExportOptions, get_exporter
    from datasets.exporters.base import Sample, make_plan
    from datasets.labels import open_run
    from datasets.malloc import reuse_freed_buffers

    reuse_freed_buffers()  # as run_export does for every export
    options = ExportOptions(shard_size=frames, format_options=format_options or {})
    plan = make_plan([Path(session)], options)
    unit = plan.splits["train"][0]
    run = open_run(Session.open(unit.session_path), unit.run)
    samples = [
        _CachedSample(Sample(lf, unit, "train", plan.objects, True))
        for lf in run.frames(pass_name=unit.pass_name, accepted=True)
    ][:distinct]
    writer = get_exporter(fmt)(Path(out), plan.objects, options)
    writer.open_shard("train", 0)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(frames):
        writer.write(writer.prepare(samples[i % len(samples)]))
    writer.close_shard()
    dt, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    return {
        "cpu": cpu,
        "frames": frames,
        "seconds": dt,
        "write_fps": frames / dt,
        "write_cpu_fps": frames / max(cpu_s, 1e-9),
    }


def _run_child(func: str, **kwargs: Any) -> dict[str, Any]:
    code = f"import json, sys; from benchmarks.export import {func}; print(json.dumps({func}(**json.loads(sys.argv[1]))))"
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
    }
    root = Path(__file__).resolve().parents[1]
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(root), env.get("PYTHONPATH", "")]))
    # an export ends with one filesystem sync (datasets.atomic.make_durable: syncfs), which
    # also waits for whatever else is still dirty: flush the earlier children's ~100 MB
    # first, so each child pays for its own writes (200 MB left dirty halve hdf5's rate)
    os.sync()
    r = subprocess.run(
        [sys.executable, "-c", code, json.dumps(kwargs)],
        capture_output=True,
        text=True,
        env=env,
        cwd=root,
    )
    if r.returncode != 0:
        raise RuntimeError(f"bench child {func} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _median(values: Any) -> float:
    return round(float(np.median(list(values))), 1)


def bench_export(
    frames: int = 150,
    memory_frames: tuple[int, int] = (60, 600),
    shard_size: int = 50,
    width: int = 640,
    height: int = 480,
    formats: tuple[str, ...] = FORMATS,
    workdir: Path | None = None,
    runs: int = 3,
) -> dict[str, Any]:
    """frames/s per format (whole export and writer alone) on one core, the median of
    `runs` runs (fps_runs: each run's), and peak RSS of the export for two archive sizes
    (memory_frames), with shards of `shard_size` frames. Frame counts are rounded up to
    whole rounds (15 frames for the APC scene)."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-export-", dir=workdir))
    try:
        small = tmp / "small"
        source = bench_session(small, width, height)
        views = len(Session.open(small).captures(round_pass(0)))
        sizes = {}
        for n in sorted({frames, *memory_frames}):
            path = tmp / f"session-{n}"
            shutil.copytree(small, path)
            replicate_rounds(path, -(-n // views))
            sizes[n] = path
        # The large size again, as sessions of the small size: a Session keeps its own journal
        # in memory (~2 KB per capture), so memory may grow with the largest session, never
        # with the number of sessions.
        small_n, large_n = memory_frames
        many = tmp / "many-sessions"
        many.mkdir()
        for i in range(max(1, large_n // small_n)):
            shutil.copytree(sizes[small_n], many / f"s{i:03d}")
        memory_runs = [(f"{small_n} frames, 1 session", sizes[small_n]), (f"{large_n} frames, 1 session", sizes[large_n]),
                (f"{large_n} frames, {max(1, large_n // small_n)} sessions", many)]  # fmt: skip
        report: dict[str, Any] = {
            "width": width,
            "height": height,
            "shard_size": shard_size,
            "input": source,
            "one_core": "each run in a fresh process pinned to one CPU, one OpenCV thread",
            "formats": {},
            "memory": {},
        }
        variants = [(f, f, {}) for f in formats]
        if "hdf5" in formats:  # the default png layout, then the array layout (lzf, no rgb filter)
            at = [v[0] for v in variants].index("hdf5") + 1
            variants[at:at] = [(name, "hdf5", fo) for name, fo in HDF5_VARIANTS.items()]
        # `runs` rounds over the variants in turn, so that the machine's drift touches all
        # of them alike; each figure is the median of its runs
        got: dict[str, list[tuple[dict, dict]]] = {name: [] for name, _, _ in variants}
        for _ in range(runs):
            for name, fmt, fo in variants:
                e = _run_child("child_export", session=str(sizes[frames]), fmt=fmt,
                               out=str(tmp / "o"), shard_size=shard_size, format_options=fo)  # fmt: skip
                w = _run_child("child_write", session=str(small), fmt=fmt, out=str(tmp / "w"),
                               frames=frames, format_options=fo)  # fmt: skip
                got[name].append((e, w))
                shutil.rmtree(tmp / "o")
                shutil.rmtree(tmp / "w")
        for name, fmt, fo in variants:
            es, ws = [e for e, _ in got[name]], [w for _, w in got[name]]
            report["formats"][name] = {
                "frames": es[0]["frames"],
                "fps": _median(e["fps"] for e in es),
                "write_fps": _median(w["write_fps"] for w in ws),
                "cpu_fps": _median(e["cpu_fps"] for e in es),
                "write_cpu_fps": _median(w["write_cpu_fps"] for w in ws),
                "bytes_per_frame": int(es[0]["bytes_per_frame"]),
                "fps_runs": [round(e["fps"], 1) for e in es],
            }
            if fo:
                continue
            report["memory"][name] = mem = {}
            for label, path in memory_runs:
                m = _run_child("child_export", session=str(path), fmt=fmt, out=str(tmp / "m"),
                               shard_size=shard_size)  # fmt: skip
                shutil.rmtree(tmp / "m")
                mem[label] = {
                    "frames": m["frames"],
                    "peak_rss_mb": round(m["peak_rss_mb"], 1),
                    "export_mb": round(m["peak_rss_mb"] - m["baseline_rss_mb"], 1),
                }
        hdf5 = report["formats"].get("hdf5", {})
        array = report["formats"].get("hdf5 array", {})
        report["target"] = {
            "hdf5_fps": 150,
            "layout": "png",  # the default layout, what `robolabel export --format hdf5` writes
            "met_by_export_fps": hdf5.get("fps", 0) >= 150,
            "met_by_writer_fps": hdf5.get("write_fps", 0) >= 150,
            "met_by_array_layout_export_fps": array.get("fps", 0) >= 150,
            # the throughput issue's export rates (hdf5 in its default png layout)
            "formats_fps": FORMAT_TARGET_FPS,
            "met_formats_fps": {
                f: report["formats"].get(f, {}).get("fps", 0) >= t
                for f, t in FORMAT_TARGET_FPS.items()
            },
        }
        return report
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
