"""`robolabel bench train`: how much worse is a network trained on the auto-labels than one
trained on perfect masks?

1. Simulated shelf-bin sessions, one round per benchmark object over the five-view grid, the
   accuracy bench's conditions in turn (nominal, lighting change, background moved, arm
   repeatability, depth noise x2): `train_sessions` of them are labeled (`label_session`),
   `test_sessions` more with other seeds are held out (never labeled, never trained on).
2. The labeled frames are exported twice as a user would (`export --format hdf5
   --min-quality Q`): with the auto-labels, and with `--labels gt`, the same frames with the
   simulator's exact masks.
3. The same network (same seed, same config, same number of steps) is trained on each, on
   100 % and on 10 % of the frames (a seeded tenth of the rounds: the placements a
   collection a tenth the size would hold; the 10 % runs take as many steps as the 100 %
   runs, so they differ in data only): four runs, two at a time, one CPU thread each.
4. Every model is scored on the held-out frames against the simulator's ground truth: per
   frame the F-score (Dice) of the pixels predicted as the frame's object (its class, or
   "object" with --binary) against its exact mask, averaged over the frames where the
   object shows >= 100 px; rows per category of bench accuracy. The auto / gt ratio is the
   cost of the labels.
   The networks are binary (object/background) by default; `--per-object` trains one class
   per object. Telling 18 objects apart from scratch takes several times the steps that fit
   in the bench's 10 minutes (a trial here with 8 training and 3 held-out sessions, 16
   epochs at 160x120: per-object F 0.69 auto / 0.74 gt, binary 0.91 / 0.90).
5. The real-data figure: the model trained on 100 % of the auto-labels predicts the real
   APC 2016 frames of tests/data/apc2016/scene-0000 (foreground: any object class), scored
   against their `segm` masks (segm > 0). It measures the gap between the simulator and a
   real shelf; expect it low, it is printed, never tuned.

Times are wall seconds and CPU seconds (the machine may be shared: CPU time is the figure
that does not depend on the other processes).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.accuracy import (
    CATEGORIES,
    CONDITIONS,
    MIN_VISIBLE_PX,
    benchmark_objects,
    iou_f,
    make_session,
)
from robot_io.sim.objects import CATALOG

APC_SCENE = Path(__file__).resolve().parents[1] / "tests" / "data" / "apc2016" / "scene-0000"
FRACTIONS = (0.1, 1.0)
TRAIN_SEED0, TEST_SEED0 = 7000, 9000  # session seeds: held-out scenes use other seeds


@dataclass
class BenchTrainConfig:
    """The bench's size. The default fits 10 minutes on an idle 2-core machine."""

    train_sessions: int = 6
    test_sessions: int = 2
    objects: list[str] = field(default_factory=benchmark_objects)
    grid: str = "five"
    min_quality: float = 0.8
    workers: int = 2  # processes for collection, labeling, and the training runs
    # TrainConfig fields over train's defaults; binary: see the module docstring. 10 epochs
    # of the 6 sessions' ~490 frames at 160x120: ~130 s of CPU per run, two runs at a time
    train: dict[str, Any] = field(default_factory=lambda: {"binary": True, "epochs": 10})

    def train_config(self) -> Any:
        from training.config import TrainConfig

        return TrainConfig(**{"threads": 1, **self.train})


# ---- 1. sessions ------------------------------------------------------------------------


def _session_job(args: tuple[str, int, Path, list[str], str]) -> dict[str, Any]:
    kind, i, out, objects, grid = args
    t, c = time.perf_counter(), time.process_time()
    condition = list(CONDITIONS)[i % len(CONDITIONS)]
    seed = (TRAIN_SEED0 if kind == "train" else TEST_SEED0) + i
    make_session(out, condition, seed, objects, grid)
    labeled = None
    if kind == "train":
        from labeler.run import label_session

        s = label_session(out, run="bench", overlays=False)
        labeled = {"frames": len(s.results), "accepted": s.accepted}
    return {"kind": kind, "path": str(out), "condition": condition, "seed": seed, "labels": labeled,
            "seconds": time.perf_counter() - t, "cpu_seconds": time.process_time() - c}  # fmt: skip


# ---- 3 + 4. a training run and its scores ------------------------------------------------


def score_frames(
    predictor: Any, sessions: list[Path], classes: list[str], binary: bool
) -> list[dict[str, Any]]:
    """Per held-out object frame: object, categories, gt pixels, F of its class, F of any
    object class (foreground)."""
    from datasets.session import Session

    rows = []
    for path in sessions:
        s = Session.open(path)
        captures = s.object_captures()
        for i in range(0, len(captures), 8):
            batch = captures[i : i + 8]
            frames = [s.read_frame(c) for c in batch]
            probs = predictor.probabilities([f.color for f in frames], [f.depth for f in frames])
            for c, p in zip(batch, probs, strict=True):
                gt = s.read_gt_mask(c)
                if gt is None:
                    continue
                gt = gt > 0
                name = s.round_info(c.pass_name)["objects"][0]["name"]
                pred = p.argmax(0)
                k = 1 if binary else (classes.index(name) if name in classes else -1)
                rows.append({
                    "session": path.name, "pass": c.pass_name, "view": c.view, "object": name,
                    "categories": list(CATALOG[name].categories) if name in CATALOG else [],
                    "gt_pixels": int(gt.sum()), "f": iou_f(pred == k, gt)[1],
                    "f_foreground": iou_f(pred > 0, gt)[1],
                })  # fmt: skip
    return rows


def score_apc(predictor: Any, workdir: Path) -> dict[str, Any] | None:
    """Foreground F of the real APC 2016 sample frames against segm > 0 (None without it)."""
    import cv2

    from datasets.importers.apc2016 import import_scene
    from datasets.session import Session

    if not (APC_SCENE / "cam.info.txt").is_file():
        return None
    s = Session.open(import_scene(APC_SCENE, workdir / "apc-scene-0000", find_empty=False))
    fs = []
    for c in s.object_captures():
        segm = cv2.imread(
            str(APC_SCENE / "segm" / f"frame-{c.view:06d}.segm.png"), cv2.IMREAD_UNCHANGED
        )
        if segm is None:
            continue
        f = s.read_frame(c)
        p = predictor.probabilities([f.color], [f.depth])[0]
        fs.append(iou_f(p.argmax(0) > 0, segm > 0)[1])
    return {"f_score": float(np.mean(fs)), "frames": len(fs), "scene": str(APC_SCENE)}


def _train_job(args: dict[str, Any]) -> dict[str, Any]:
    """One training run in its own process (one torch thread), then its scores."""
    import torch

    from training.config import TrainConfig
    from training.predict import Predictor
    from training.shards import Frames, open_exports
    from training.train import fit

    torch.set_num_threads(1)
    config = TrainConfig(**args["config"])
    z = np.load(args["frames"])
    frames = Frames(
        z["rgb"], z["depth"], z["valid"], z["target"], z["weight"], [str(k) for k in z["keys"]]
    )
    exports = open_exports([Path(args["export"])])
    t, c = time.perf_counter(), time.process_time()
    result = fit(frames, args["classes"], exports, Path(args["out"]), config)
    train_s, train_cpu = time.perf_counter() - t, time.process_time() - c
    t, c = time.perf_counter(), time.process_time()
    predictor = Predictor(Path(args["out"]))
    rows = score_frames(predictor, [Path(p) for p in args["test"]], args["classes"], config.binary)
    apc = score_apc(predictor, Path(args["out"])) if args["apc"] else None
    return {"name": args["name"], "rows": rows, "apc": apc, "loss": result.loss,
            "frames_used": result.record["frames"]["used"], "train_s": train_s, "train_cpu_s": train_cpu,
            "score_s": time.perf_counter() - t, "score_cpu_s": time.process_time() - c}  # fmt: skip


# ---- the whole bench --------------------------------------------------------------------


def _cpu() -> float:
    """CPU seconds of this process and of its finished (reaped) child processes."""
    import resource

    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + c.ru_utime + c.ru_stime


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    vis = [r for r in rows if r["gt_pixels"] >= MIN_VISIBLE_PX]
    out = {"f_score": float(np.mean([r["f"] for r in vis])) if vis else 0.0,
           "f_foreground": float(np.mean([r["f_foreground"] for r in vis])) if vis else 0.0,
           "frames": len(vis)}  # fmt: skip
    out["categories"] = {
        c: float(np.mean([r["f"] for r in sel]))
        if (sel := [r for r in vis if c in r["categories"]])
        else None
        for c in CATEGORIES
    }
    return out


def bench_train(
    config: BenchTrainConfig | None = None,
    workdir: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the bench (see the module docstring); returns the JSON figures."""
    from datasets.exporters import ExportOptions, export
    from training.shards import class_names, load_frames, open_exports

    config = config or BenchTrainConfig()
    tc = config.train_config()
    say = progress or (lambda message: None)
    t_all, c_all = time.perf_counter(), _cpu()
    seconds: dict[str, float] = {}
    cpu: dict[str, float] = {}
    spawn = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="robolabel-bench-train-", dir=workdir) as tmp:
        root = Path(tmp)
        # 1. sessions
        say(
            f"collecting {config.train_sessions} + {config.test_sessions} simulated sessions, labeling {config.train_sessions}"
        )
        jobs = [
            ("train", i, root / "train" / f"s{i:02d}", config.objects, config.grid)
            for i in range(config.train_sessions)
        ]
        jobs += [
            ("test", i, root / "test" / f"s{i:02d}", config.objects, config.grid)
            for i in range(config.test_sessions)
        ]
        t, c = time.perf_counter(), _cpu()
        with ProcessPoolExecutor(config.workers, mp_context=spawn) as ex:
            sessions = list(ex.map(_session_job, jobs))
        seconds["sessions"], cpu["sessions"] = time.perf_counter() - t, _cpu() - c
        train_paths = [Path(s["path"]) for s in sessions if s["kind"] == "train"]
        test_paths = [Path(s["path"]) for s in sessions if s["kind"] == "test"]
        # 2. exports
        say("exporting the labeled frames twice: auto-labels and ground truth")
        t, c = time.perf_counter(), _cpu()
        shards = {}
        for labels in ("auto", "gt"):
            opts = ExportOptions(run="bench", min_quality=config.min_quality, labels=labels)
            shards[labels] = export(train_paths, "hdf5", root / f"shards-{labels}", opts).out
        seconds["export"], cpu["export"] = time.perf_counter() - t, _cpu() - c
        # frames at the network's size, read once per export, handed to the runs as .npy
        say("reading the shards")
        t, c = time.perf_counter(), _cpu()
        classes: dict[str, list[str]] = {}
        n_frames: dict[str, int] = {}
        for labels, path in shards.items():
            exports = open_exports([path])
            classes[labels] = class_names(exports, tc.binary)
            frames = load_frames(
                exports, tc.split, (tc.width, tc.height), tc.binary, config.workers
            )
            n_frames[labels] = len(frames)
            np.savez(root / f"frames-{labels}.npz", rgb=frames.rgb, depth=frames.depth, valid=frames.valid,
                     target=frames.target, weight=frames.weight, keys=np.array(frames.keys))  # fmt: skip
        seconds["read_shards"], cpu["read_shards"] = time.perf_counter() - t, _cpu() - c
        if classes["auto"] != classes["gt"] or n_frames["auto"] != n_frames["gt"]:
            raise RuntimeError(f"the two exports differ: {n_frames} frames, classes {classes}")
        # 3 + 4. the runs: same steps for every run (those of one pass over all frames)
        steps = tc.steps_per_epoch or math.ceil(n_frames["auto"] / tc.batch_size)
        run_config = dataclasses.replace(tc, steps_per_epoch=steps)
        runs = []
        for fraction in sorted(FRACTIONS, reverse=True):
            for labels in ("auto", "gt"):
                name = f"{labels}-{fraction:g}"
                runs.append({
                    "name": name, "config": {**run_config.to_dict(), "fraction": fraction},
                    "frames": str(root / f"frames-{labels}.npz"), "export": str(shards[labels]),
                    "classes": classes[labels], "out": str(root / "models" / name),
                    "test": [str(p) for p in test_paths], "apc": name == "auto-1",
                })  # fmt: skip
        say(f"training {len(runs)} models ({run_config.epochs} epochs x {steps} steps at "
            f"{tc.width}x{tc.height}), {config.workers} at a time, and scoring them")  # fmt: skip
        t, c = time.perf_counter(), _cpu()
        with ProcessPoolExecutor(config.workers, mp_context=spawn) as ex:
            results = {r["name"]: r for r in ex.map(_train_job, runs)}
        seconds["train_and_score"], cpu["train_and_score"] = time.perf_counter() - t, _cpu() - c
    seconds["total"], cpu["total"] = time.perf_counter() - t_all, _cpu() - c_all
    summaries = {name: _summary(r["rows"]) for name, r in results.items()}
    auto, gt = summaries["auto-1"], summaries["gt-1"]
    rows = {c: {"auto_f": auto["categories"][c], "gt_f": gt["categories"][c],
                "frames": sum(c in r["categories"] and r["gt_pixels"] >= MIN_VISIBLE_PX for r in results["auto-1"]["rows"])}
            for c in CATEGORIES}  # fmt: skip
    fractions = {f"{f:g}" if f < 1 else "1.0": {
        "auto_f": summaries[f"auto-{f:g}"]["f_score"], "gt_f": summaries[f"gt-{f:g}"]["f_score"],
        "frames": results[f"auto-{f:g}"]["frames_used"]} for f in FRACTIONS}  # fmt: skip
    ratio = auto["f_score"] / gt["f_score"] if gt["f_score"] > 0 else float("nan")
    net = results["auto-1"]
    out = {
        "auto": {
            "f_score": auto["f_score"],
            "f_foreground": auto["f_foreground"],
            "loss": net["loss"],
        },
        "gt": {
            "f_score": gt["f_score"],
            "f_foreground": gt["f_foreground"],
            "loss": results["gt-1"]["loss"],
        },
        "ratio": ratio,
        "rows": rows,
        "data_fraction": fractions,
        "train_s": net["train_s"],
        "train_cpu_s": net["train_cpu_s"],
        "frames": n_frames["auto"],
        "test_frames": auto["frames"],
        "real_apc2016": net["apc"],
        "setup": {
            "train_sessions": config.train_sessions,
            "test_sessions": config.test_sessions,
            "objects": len(config.objects),
            "grid": config.grid,
            "min_quality": config.min_quality,
            "resolution": f"{tc.width}x{tc.height}",
            "inputs": tc.inputs,
            "binary": tc.binary,
            "classes": len(classes["auto"]),
            "epochs": tc.epochs,
            "steps_per_epoch": steps,
            "batch_size": tc.batch_size,
            "runs_in_parallel": config.workers,
            "threads_per_run": 1,
        },  # fmt: skip
        "sessions": sessions,
        "seconds": {k: round(v, 1) for k, v in seconds.items()},
        "cpu_seconds": {k: round(v, 1) for k, v in cpu.items()},
        "cpus": os.cpu_count(),
        "load_average": list(os.getloadavg()),
    }
    out["targets"] = {
        "ratio >= 0.95": bool(ratio >= 0.95),
        "F(100 %) > F(10 %)": bool(fractions["1.0"]["auto_f"] > fractions["0.1"]["auto_f"]),
        "whole bench <= 600 s": bool(seconds["total"] <= 600),
    }
    return out
