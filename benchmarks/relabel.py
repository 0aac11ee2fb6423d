"""`robolabel bench relabel`: batch relabeling throughput on this machine, in one run.

Input: a generated archive of simulated shelf-bin sessions (the paper's 15-view grid, five
object rounds each: 75 object frames per session, 640x480), enough sessions for `frames`
object frames; built once and cached (default ~/.cache/robolabel/bench-relabel/, or
--archive DIR). The background models are built into the sessions' caches before the
first measurement, so every configuration starts from the same state (the model build is
once per session and is reported on its own).

Measured, each as a fresh labels run of the whole archive through `labeler.batch.relabel`
(the command's code path, start-up of the workers included):

- 1 local worker process, 2 local worker processes, a 2-worker `distributed.LocalCluster`;
- frames/s over the wall time of the whole relabel (start-up, model loading, the run scan
  and the round consensus included) and the steady rate (from the first batch sent to the
  last batch back); each batch holds whole rounds and runs their consensus (its worker
  time per frame is `stages_ms.consensus`), and a round no batch could fuse gets it in a
  phase after the batches (`consensus_s`, 0 on a fresh run), so
  `steady_fps_with_consensus` = frames / (steady time + consensus_s);
  the ratios 2 workers / 1 worker (target >= 1.8) and LocalCluster / 2-worker pool (target
  within 10%) of both; worker CPU ms per frame (equal for 1 and 2 workers = no
  oversubscription; it moves less than the wall rates with other load on the machine, but
  it moves) and the 1-minute load average after each run (a load above the worker count
  slows the wall rates);
- memory: peak RSS of each worker during its first task and during its last task, and the
  largest over the run (VmHWM, reset at the start of each task): flat = last ~ first;
- the projected wall time to relabel 136,575 frames here at the best steady rate with
  the round consensus (`projection.batches_fps`: the batches alone);
- `stages_ms`: where a worker's time goes, ms per labeled frame (read: decode the frame's
  PNGs; label: label_frame; write: encode and stage the label files, and the batch's
  commit; consensus: the round consensus of the batch's rounds, its writes staged; other:
  the rest of the batch task), wall and CPU (`stages_cpu_ms`), summed by
  the workers in the same run as its frames/s: each run has its own, and the headline is
  the 1-worker run's (no second worker competing for the core or the disk).

Rounds: the three run `repeat` times (default 4), in the order pool-1, pool-2, cluster and
then reversed, and so on (ABC CBA: pool-2 always runs next to each of the others, and over
each pair of rounds a drift of the machine's speed cancels). This machine may be shared:
the same configuration's worker CPU per frame moves by +-10% from one minute to the next,
which is the size of the target. So each ratio is taken within a round, between runs made
one after the other, and the headline is its geometric mean over the rounds (the spread
is reported too), rather than a ratio of two runs made minutes apart. The absolute rates,
memory and projection are each configuration's fastest round. Every round is in the JSON.
The runs are removed afterwards; the archive (and its model caches) stay for the next bench.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from statistics import geometric_mean
from typing import Any

PAPER_FRAMES = 136_575
ROUNDS_PER_SESSION = 5
VIEWS = 15
ARCHIVE_KEY = "shelf15-r5-v1"


def default_archive_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "robolabel" / "bench-relabel"


def _objects(i: int) -> list[str]:
    from robot_io.sim.objects import CATALOG

    names = list(CATALOG)
    return [names[(i * ROUNDS_PER_SESSION + k) % len(names)] for k in range(ROUNDS_PER_SESSION)]


def bench_archive(root: Path, frames: int = 600) -> Path:
    """A folder of simulated sessions with >= `frames` object frames (cached: sessions that
    are complete are reused; an incomplete one is rebuilt)."""
    from collector.runner import collect_sim_session
    from datasets.session import Session

    folder = Path(root) / ARCHIVE_KEY
    folder.mkdir(parents=True, exist_ok=True)
    n_sessions = -(-frames // (ROUNDS_PER_SESSION * VIEWS))
    for i in range(n_sessions):
        path = folder / f"session-{i:03d}"
        want = ROUNDS_PER_SESSION * VIEWS
        if Session.is_session(path):
            try:
                if len(Session.open(path).object_captures()) == want:
                    continue
            except Exception:
                pass
            shutil.rmtree(path)
        tmp = folder / f".tmp-session-{i:03d}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        collect_sim_session(tmp, objects=_objects(i), rounds=1, grid="full", seed=100 + i)
        tmp.rename(path)
    return folder


def _sessions(folder: Path, n: int) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.name.startswith("session-"))[:n]


def warm_models(sessions: list[Path]) -> float:
    """Build (or load) every session's background model into its cache; seconds taken."""
    from datasets.session import Session
    from labeler.background import load_background_model
    from labeler.config import LabelerConfig

    t0 = time.perf_counter()
    cfg = LabelerConfig()
    for p in sessions:
        load_background_model(Session.open(p), cfg)
    return time.perf_counter() - t0


def _memory(summary: Any) -> list[dict[str, Any]]:
    """Per worker: peak RSS during its first and last batch, the peaks at batches 1, 2, 4,
    ..., and the growth over the second half of its batches (last - the peak at the power
    of two nearest below half its batch count): ~0 = flat."""
    out = []
    for key, m in sorted(summary.worker_memory.items()):
        series = {int(k): v for k, v in m.get("peak_mb_at_batch", {}).items()}
        half = max((k for k in series if k <= max(1, m.get("batches", 1) // 2)), default=1)
        out.append(
            {
                "worker": key,
                "tasks": m["tasks"],
                "batches": m.get("batches", 0),
                "first_task_peak_mb": m["first_peak_mb"],
                "last_task_peak_mb": m["last_peak_mb"],
                "max_peak_mb": m["max_peak_mb"],
                "peak_mb_at_batch": m.get("peak_mb_at_batch", {}),
                "growth_mb": round(m["last_peak_mb"] - m["first_peak_mb"], 1),
                "growth_second_half_mb": round(m["last_peak_mb"] - series.get(half, 0.0), 1),
                "threads": m["threads"],
                "cv2_threads": m["cv2_threads"],
            }
        )
    return out


def _measure(sessions: list[Path], name: str, kwargs: dict[str, Any], keep: bool) -> dict:
    from labeler.batch import relabel

    run = f"bench-{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        s = relabel(sessions, run=run, **kwargs)
    finally:
        if not keep:
            for p in sessions:
                shutil.rmtree(p / "labels" / run, ignore_errors=True)
    return {
        "executor": s.executor,
        "workers": s.workers,
        "frames": s.frames,
        "labeled": s.labeled,
        "rejected": s.rejected,
        "bad": len(s.bad),
        "wall_s": s.wall_s,
        "prepare_s": s.prepare_s,
        "fps": round(s.fps, 2),
        "label_fps": round(s.label_fps, 2),
        "consensus_s": s.consensus_s,
        # the steady rate of a whole relabel: the batches' steady time plus the round
        # consensus that follows them (what the projection uses)
        "steady_fps_with_consensus": round(
            (s.labeled + s.recovered) / (s.label_s + s.consensus_s), 2
        )
        if s.label_s + s.consensus_s > 0
        else 0.0,
        # the round consensus's worker time per frame: in the batches, and in the phase
        "consensus_ms_per_frame": round(
            s.stages_ms.get("consensus", 0.0) + 1000 * s.consensus_s / max(s.labeled, 1), 2
        ),
        "cpu_ms_per_frame": s.cpu_ms_per_frame,
        "stages_ms": s.stages_ms,
        "stages_cpu_ms": s.stages_cpu_ms,
        "loadavg_1min_after": round(os.getloadavg()[0], 2),
        "memory": _memory(s),
    }


def _ratios(runs: dict[str, dict[str, Any]]) -> dict[str, float]:
    """The ratios of one round's runs: wall frames/s, steady frames/s, CPU per frame."""

    def ratio(a: str, b: str, key: str) -> float:
        return round(runs[a][key] / runs[b][key], 3) if runs[b][key] else 0.0

    return {
        "pool2_over_pool1": ratio("pool-2", "pool-1", "fps"),
        "cluster2_over_pool2": ratio("local-cluster-2", "pool-2", "fps"),
        "steady_pool2_over_pool1": ratio("pool-2", "pool-1", "label_fps"),
        "steady_cluster2_over_pool2": ratio("local-cluster-2", "pool-2", "label_fps"),
        "cpu_per_frame_pool2_over_pool1": ratio("pool-2", "pool-1", "cpu_ms_per_frame"),
        "cpu_per_frame_cluster2_over_pool2": ratio("local-cluster-2", "pool-2", "cpu_ms_per_frame"),
    }


def _mean_ratios(rounds: list[dict[str, float]]) -> dict[str, float]:
    """Geometric mean of each ratio over the rounds (a ratio's natural mean: x and 1/x
    average to 1)."""
    return {
        key: round(geometric_mean([x[key] for x in rounds]), 3)
        if all(x[key] > 0 for x in rounds)
        else 0.0
        for key in rounds[0]
    }


def bench_relabel(
    frames: int = 600, archive: Path | None = None, repeat: int = 4, keep_runs: bool = False
) -> dict[str, Any]:
    """Run the three configurations on the same archive, `repeat` rounds (ABC CBA ...); see
    the module docstring."""
    t0 = time.perf_counter()
    folder = bench_archive(archive or default_archive_root(), frames)
    archive_s = time.perf_counter() - t0
    sessions = _sessions(folder, -(-frames // (ROUNDS_PER_SESSION * VIEWS)))
    model_s = warm_models(sessions)
    configs = [
        ("pool-1", {"workers": 1}),
        ("pool-2", {"workers": 2}),
        ("local-cluster-2", {"workers": 2, "local_cluster": True}),
    ]
    report: dict[str, Any] = {
        "archive": str(folder),
        "sessions": len(sessions),
        "frames": 0,
        "resolution": "640x480",
        "cpus": os.cpu_count(),
        "repeat": repeat,
        "loadavg_at_start": [round(v, 2) for v in os.getloadavg()],
        "archive_build_s": round(archive_s, 1),
        "model_warmup_s": round(model_s, 1),
        "runs": {},
        "all_rounds": {name: [] for name, _ in configs},
        "round_order": [],
        "round_ratios": [],
    }
    for k in range(max(1, repeat)):
        order = configs if k % 2 == 0 else configs[::-1]
        report["round_order"].append([name for name, _ in order])
        this: dict[str, dict[str, Any]] = {}
        for name, kwargs in order:
            m = this[name] = _measure(sessions, name, kwargs, keep_runs)
            report["frames"] = m["frames"]
            report["all_rounds"][name].append(
                {
                    key: m[key]
                    for key in ("fps", "label_fps", "cpu_ms_per_frame", "loadavg_1min_after")
                }
            )
            best = report["runs"].get(name)
            if best is None or m["label_fps"] > best["label_fps"]:
                report["runs"][name] = m
        report["round_ratios"].append(_ratios(this))
    report["ratios"] = r = _mean_ratios(report["round_ratios"])
    report["ratio_spread"] = {
        key: [
            min(x[key] for x in report["round_ratios"]),
            max(x[key] for x in report["round_ratios"]),
        ]
        for key in r
    }
    report["targets"] = {
        "pool2_over_pool1_ge_1.8": r["pool2_over_pool1"] >= 1.8,
        "cluster_within_10pct_of_pool": abs(r["cluster2_over_pool2"] - 1.0) <= 0.10,
        "steady_pool2_over_pool1_ge_1.8": r["steady_pool2_over_pool1"] >= 1.8,
        "steady_cluster_within_10pct_of_pool": abs(r["steady_cluster2_over_pool2"] - 1.0) <= 0.10,
    }
    runs = report["runs"]
    report["stages_run"] = "pool-1"
    report["stages_ms"] = runs["pool-1"]["stages_ms"]
    report["stages_cpu_ms"] = runs["pool-1"]["stages_cpu_ms"]
    best = max(x["label_fps"] for x in runs.values())
    growth = [m["growth_mb"] for run in runs.values() for m in run["memory"]]
    late = [m["growth_second_half_mb"] for run in runs.values() for m in run["memory"]]
    report["memory_flat"] = {
        "max_growth_mb": max(growth) if growth else None,
        "max_growth_second_half_mb": max(late) if late else None,
        "note": "growth: peak RSS of a worker's last batch - of its first batch (the first "
        "holds one background model, later ones up to MODEL_CACHE=2, ~10 MB each); second "
        "half: last batch - the batch at about half of its batches",
    }
    # the projection: the best steady rate with the round consensus (in the batches, and
    # in a phase after them for rounds no batch fused)
    whole = max(x["steady_fps_with_consensus"] for x in runs.values())
    seconds = PAPER_FRAMES / whole if whole > 0 else float("inf")
    report["projection"] = {
        "frames": PAPER_FRAMES,
        "at_fps": whole,
        "batches_fps": best,  # the batches alone (the best steady rate)
        "consensus_ms_per_frame": min(x["consensus_ms_per_frame"] for x in runs.values()),
        "seconds": round(seconds),
        "hours": round(seconds / 3600, 2),
    }
    return report
