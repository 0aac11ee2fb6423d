"""`robolabel bench accuracy --clutter`: cluttered tote sessions, labeled into instances,
scored per instance against the simulator's exact masks.

For each seed a tote session is collected with `collect --clutter --auto-place` (the
objects added one per round, stacked, leaning, touching) over the ten-view grid subset and
labeled (`labeler.clutter`). Every instance of every labeled frame (value k of the label's
mask against value k of the simulator's visible mask) is one score: IoU, and whether the
label names it as the simulator does. Its occlusion is the simulator's: 1 - visible
pixels / pixels of its full silhouette (the object alone in the scene), so the rows by
occlusion are ground truth, not the labeler's own estimate. Instances showing fewer than
MIN_VISIBLE_PX pixels are counted apart (no meaningful IoU).
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.accuracy import MIN_VISIBLE_PX, iou_f
from collector.runner import collect_sim_session
from datasets.labels import open_run
from datasets.session import Session
from labeler.config import LabelerConfig
from labeler.run import label_session

# every benchmark category, added in this order: textured and plain boxes, thin, specular,
# no depth (black, transparent), small, deformable
CLUTTER_OBJECTS = [
    "cracker_box", "kraft_box", "envelope", "soda_can", "black_foam_block", "book",
    "water_bottle", "dice", "tea_box", "cloth",
]  # fmt: skip
BINS = ((0.0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.0))
TARGET_MEAN, TARGET_BELOW_HALF = 0.90, 0.90


def bin_name(lo: float, hi: float) -> str:
    return f"occlusion_{round(lo * 100)}_{round(hi * 100)}"


@dataclass
class InstanceScore:
    seed: int
    pass_name: str
    view: int
    value: int
    name: str
    label_name: str | None
    visible_px: int
    full_px: int
    occlusion: float
    iou: float
    accepted: bool

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class ClutterResult:
    seeds: list[int]
    objects: list[str]
    instances: list[InstanceScore] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def visible(self) -> list[InstanceScore]:
        return [s for s in self.instances if s.visible_px >= MIN_VISIBLE_PX]

    def figures(self) -> dict[str, Any]:
        vis = self.visible
        out: dict[str, Any] = {}
        for lo, hi in BINS:
            sel = [s for s in vis if lo <= s.occlusion < hi or (hi == 1.0 and s.occlusion == 1.0)]
            out[bin_name(lo, hi)] = {
                "iou": float(np.mean([s.iou for s in sel])) if sel else None,
                "instances": len(sel),
            }
        out["mean_iou"] = float(np.mean([s.iou for s in vis])) if vis else None
        out["instances"] = len(vis)
        out["hidden_instances"] = len(self.instances) - len(vis)
        out["names_right"] = sum(s.label_name == s.name for s in self.instances)
        out["names_total"] = len(self.instances)
        out["accepted"] = float(np.mean([s.accepted for s in vis])) if vis else None
        out["accepted_mean_iou"] = (
            float(np.mean([s.iou for s in vis if s.accepted]))
            if any(s.accepted for s in vis)
            else None
        )
        return out

    def to_dict(self) -> dict[str, Any]:
        fig = self.figures()
        flat = {f"clutter.{b}.iou": fig[b]["iou"] for b in (bin_name(*x) for x in BINS)}
        flat["clutter.mean_iou"] = fig["mean_iou"]
        return {
            **flat,
            "clutter": fig,
            "seeds": self.seeds,
            "objects": self.objects,
            "seconds": self.seconds,
            "misses": check_clutter_targets(self),
            "instances": [s.to_dict() for s in self.instances],
        }


def check_clutter_targets(result: ClutterResult) -> list[str]:
    """The issue's clutter targets that the result misses (empty = all met)."""
    fig = result.figures()
    misses = []
    if fig["mean_iou"] is None or fig["mean_iou"] < TARGET_MEAN:
        misses.append(f"clutter mean instance IoU {fig['mean_iou']} < {TARGET_MEAN}")
    for lo, hi in BINS[:2]:
        row = fig[bin_name(lo, hi)]
        if row["iou"] is not None and row["iou"] < TARGET_BELOW_HALF:
            misses.append(f"{bin_name(lo, hi)}: IoU {row['iou']:.3f} < {TARGET_BELOW_HALF}")
    if fig["names_right"] != fig["names_total"]:
        misses.append(f"{fig['names_total'] - fig['names_right']} instances carry a wrong name")
    return misses


def score_clutter_session(path: Path, seed: int, run: str) -> list[InstanceScore]:
    """Per-instance scores of every labeled frame of a clutter session's labels run."""
    session = Session.open(path)
    labels = open_run(session, run)
    out = []
    for c in session.object_captures():
        lf = labels.load(c)
        gt = session.read_gt_mask(c)
        if lf is None or gt is None:
            continue
        full = session.read_gt_full(c)
        mask = lf.mask() if lf.has_mask else np.zeros_like(gt)
        names = {int(o["value"]): o["name"] for o in lf.objects}
        placed = session.round_info(c.pass_name)["objects"]
        for k, rec in enumerate(placed, start=1):
            value = int(rec.get("mask_value", k))
            vis = gt == value
            n_full = int(full[value].sum()) if value in full else int(vis.sum())
            occ = 1.0 - vis.sum() / n_full if n_full else 1.0
            out.append(
                InstanceScore(
                    seed,
                    c.pass_name,
                    c.view,
                    value,
                    rec["name"],
                    names.get(value),
                    int(vis.sum()),
                    n_full,
                    round(float(occ), 4),
                    iou_f(mask == value, vis)[0],
                    lf.accepted,
                )  # fmt: skip
            )
    return out


def bench_clutter(
    seed: int = 0,
    seeds: int = 2,
    objects: list[str] | None = None,
    grid: str = "ten",
    config: LabelerConfig | None = None,
    workdir: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> ClutterResult:
    """Collect `seeds` clutter sessions (seeds seed, seed+1, ...), label, score instances."""
    objects = list(objects or CLUTTER_OBJECTS)
    seed_list = [seed + i for i in range(seeds)]
    result = ClutterResult(seed_list, objects)
    gen = lab = 0.0
    with tempfile.TemporaryDirectory(prefix="robolabel-clutter-", dir=workdir) as tmp:
        for s in seed_list:
            out = Path(tmp) / f"seed{s}"
            if progress:
                progress(f"seed {s}: collecting {len(objects)} clutter rounds")
            t = time.perf_counter()
            collect_sim_session(out, workcell="tote", objects=objects, grid=grid, seed=s,
                                clutter=True)  # fmt: skip
            gen += time.perf_counter() - t
            if progress:
                progress(f"seed {s}: labeling")
            t = time.perf_counter()
            label_session(out, run="bench", config=config, overlays=False)
            result.instances += score_clutter_session(out, s, "bench")
            lab += time.perf_counter() - t
    result.seconds = {"collect": round(gen, 1), "label_and_score": round(lab, 1)}
    return result


def clutter_json(result: ClutterResult) -> str:
    return json.dumps(result.to_dict(), indent=2)
