"""`robolabel bench accuracy`: label fresh simulated sessions and score against ground truth.

For each seed and each condition (nominal, lighting change, background moved, arm
repeatability error, depth noise doubled, and the real-sensor conditions of
robot_io.sim.conditions: IR projector shadows, correlated stereo noise and planar bias,
auto-exposure and white balance drift, a local shadow, changes outside the workcell, the
workcell displaced, lens distortion, capture while the arm settles, a stereo camera's band
without depth, a range scale that drifts between the passes) a shelf-bin session is
collected in the simulator with one round per benchmark object (every category: thin, no
depth, dark/specular, deformable, small, textured, plain) over the five-view grid subset,
then labeled. Every object frame is scored three ways against the simulator's exact mask (2D
pipeline alone, 3D pipeline alone, fused): IoU and F-score. Rows: all frames, per category
(over every condition), per condition (over every object). The quality score is scored too:
of the frames whose fused IoU < 0.8, the share it rejects; of those with IoU >= 0.9, the
share it rejects by mistake."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from collector.runner import collect_sim_session
from datasets.session import Session
from labeler.background import load_background_model
from labeler.config import LabelerConfig
from labeler.label import label_frame
from robot_io.sim.conditions import SENSOR_CONDITIONS
from robot_io.sim.objects import CATALOG

CATEGORIES = ("thin", "no_depth", "dark_specular", "deformable", "small", "textured", "plain")
CONDITIONS: dict[str, dict[str, dict[str, Any]]] = {
    "nominal": {},
    "lighting change": {"camera": {"lighting_change": 0.3}},
    "background moved": {"camera": {"background_shift_m": 0.02}},
    "arm repeatability": {"arm": {"repeatability_m": 0.002}},
    "depth noise x2": {"camera": {"depth_noise_scale": 2.0}},
    **SENSOR_CONDITIONS,  # harder, as a real sensor: robot_io/sim/conditions.py
}
PIPELINES = ("2d", "3d", "fused", "consensus")
BAD_IOU, GOOD_IOU = 0.8, 0.9
# frames in which the object shows fewer pixels than this (hidden behind the front lip from
# the low viewpoints) have no meaningful IoU; they are counted apart (see `hidden()`)
MIN_VISIBLE_PX = 100


def benchmark_objects() -> list[str]:
    """Catalog objects in any benchmark category, in catalog order."""
    return [n for n, o in CATALOG.items() if any(c in o.categories for c in CATEGORIES)]


def iou_f(pred: np.ndarray | None, gt: np.ndarray) -> tuple[float, float]:
    """IoU and F-score (Dice) of two boolean masks; both empty counts as 1."""
    if pred is None:
        pred = np.zeros_like(gt)
    inter = int((pred & gt).sum())
    union = int((pred | gt).sum())
    total = int(pred.sum()) + int(gt.sum())
    if union == 0:
        return 1.0, 1.0
    return inter / union, 2 * inter / total


@dataclass
class FrameScore:
    seed: int
    condition: str
    pass_name: str
    view: int
    object: str
    categories: list[str]
    gt_pixels: int
    iou: dict[str, float]
    f: dict[str, float]
    accepted: bool
    quality: float
    reason: str | None
    ms: float
    accepted_consensus: bool = False  # accepted after the round consensus
    consensus_ms: float = 0.0  # the round consensus' wall time, shared out over its views
    factors: dict[str, float] = field(default_factory=dict)  # the per-view quality factors
    agreement: float | None = None  # IoU of the per-view mask with the round's consensus

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class AccuracyResult:
    seeds: list[int]
    frames: list[FrameScore] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)

    def describe(self) -> str:
        views = len({f.view for f in self.frames})
        objects = len({f.object for f in self.frames})
        conditions = len({f.condition for f in self.frames})
        return f"{views} views x {objects} objects x {conditions} conditions per seed"

    @property
    def visible(self) -> list[FrameScore]:
        return [f for f in self.frames if f.gt_pixels >= MIN_VISIBLE_PX]

    def hidden(self) -> dict[str, Any]:
        """Frames where the object is (nearly) hidden: how many, and how many the labeler
        rejected (a label of a hidden object should not be trained on)."""
        h = [f for f in self.frames if f.gt_pixels < MIN_VISIBLE_PX]
        return {
            "frames": len(h),
            "rejected": sum(not f.accepted for f in h),
            "min_visible_px": MIN_VISIBLE_PX,
            "fused_iou_all_frames": float(np.mean([f.iou["fused"] for f in self.frames]))
            if self.frames
            else None,
        }

    def rows(self) -> list[dict[str, Any]]:
        """Summary rows over the visible frames: all, per category (over every condition),
        per condition (over every object): mean IoU and F per pipeline."""
        vis = self.visible
        groups: list[tuple[str, str, list[FrameScore]]] = [("all", "all frames", vis)]
        for c in CATEGORIES:
            groups.append(("category", c, [f for f in vis if c in f.categories]))
        for c in CONDITIONS:
            groups.append(("condition", c, [f for f in vis if f.condition == c]))
        out = []
        for kind, name, sel in groups:
            if not sel:
                continue
            row: dict[str, Any] = {"group": kind, "name": name, "frames": len(sel)}
            for p in PIPELINES:
                row[f"iou_{p}"] = float(np.mean([f.iou[p] for f in sel]))
                row[f"f_{p}"] = float(np.mean([f.f[p] for f in sel]))
            row["rejected"] = float(np.mean([not f.accepted for f in sel]))
            row["rejected_consensus"] = float(np.mean([not f.accepted_consensus for f in sel]))
            out.append(row)
        return out

    def quality_score(self) -> dict[str, Any]:
        bad = [f for f in self.visible if f.iou["fused"] < BAD_IOU]
        good = [f for f in self.visible if f.iou["fused"] >= GOOD_IOU]
        return {
            "bad_frames": len(bad),
            "bad_rejected": float(np.mean([not f.accepted for f in bad])) if bad else None,
            "good_frames": len(good),
            "good_rejected": float(np.mean([not f.accepted for f in good])) if good else None,
            "accepted_mean_iou": float(
                np.mean([f.iou["fused"] for f in self.visible if f.accepted] or [0.0])
            ),
            "consensus": self.consensus_quality(),
        }

    def consensus_quality(self) -> dict[str, Any]:
        """The rejection figures after the round consensus (IoU of the corrected masks)."""
        bad = [f for f in self.visible if f.iou["consensus"] < BAD_IOU]
        good = [f for f in self.visible if f.iou["consensus"] >= GOOD_IOU]
        vis = self.visible
        return {
            "bad_frames": len(bad),
            "bad_rejected": float(np.mean([not f.accepted_consensus for f in bad]))
            if bad
            else None,
            "good_frames": len(good),
            "good_rejected": float(np.mean([not f.accepted_consensus for f in good]))
            if good
            else None,
            "accepted_share": float(np.mean([f.accepted_consensus for f in vis])) if vis else None,
            "accepted_share_per_view": float(np.mean([f.accepted for f in vis])) if vis else None,
            "consensus_ms_mean": float(np.mean([f.consensus_ms for f in vis])) if vis else None,
            "label_ms_mean": float(np.mean([f.ms for f in vis])) if vis else None,
        }

    def to_dict(self) -> dict[str, Any]:
        return {
            "seeds": self.seeds,
            "rows": self.rows(),
            "quality_score": self.quality_score(),
            "hidden": self.hidden(),
            "seconds": self.seconds,
            "frames": [f.to_dict() for f in self.frames],
        }


def make_session(out: Path, condition: str, seed: int, objects: list[str], grid: str) -> Path:
    opts = CONDITIONS[condition]
    return collect_sim_session(
        out,
        workcell="shelf_bin",
        objects=objects,
        rounds=1,
        grid=grid,
        seed=seed,
        camera_options=dict(opts.get("camera", {})),
        arm_options=dict(opts.get("arm", {})),
    )


def score_session(path: Path, condition: str, seed: int, config: LabelerConfig) -> list[FrameScore]:
    """Every object frame scored per pipeline; "consensus": the fused masks of each round
    corrected by the round consensus (labeler.consensus), accepted as the labeler's
    round_consensus step decides it."""
    from labeler.consensus import ConsensusView, round_consensus
    from labeler.round_consensus import consensus_quality

    session = Session.open(path)
    model = load_background_model(session, config)
    scores = []
    rounds: dict[str, list[tuple[FrameScore, Any, np.ndarray, np.ndarray | None]]] = {}
    for c in session.object_captures():
        frame = session.read_frame(c)
        bg = (
            session.read_frame(session.background(c.view))
            if session.has("background", c.view)
            else None
        )
        gt_raw = session.read_gt_mask(c)
        if gt_raw is None:
            continue
        gt = gt_raw > 0
        t = time.perf_counter()
        label = label_frame(frame, bg, model, config, single_masks=True)
        ms = (time.perf_counter() - t) * 1000
        objects = session.round_info(c.pass_name)["objects"]
        name = objects[0]["name"] if objects else ""
        fused = None if label.mask is None else label.mask > 0
        ious, fs = {}, {}
        for p, m in (("2d", label.mask2d), ("3d", label.mask3d), ("fused", fused)):
            ious[p], fs[p] = iou_f(m, gt)
        scores.append(
            FrameScore(
                seed,
                condition,
                c.pass_name,
                c.view,
                name,
                list(CATALOG[name].categories) if name in CATALOG else [],
                int(gt.sum()),
                ious,
                fs,
                label.accepted,
                label.quality,
                label.reason,
                ms,
                factors=dict((label.stats.get("quality") or {}).get("factors") or {}),
            )  # fmt: skip
        )
        view = ConsensusView(
            np.zeros_like(gt) if fused is None else fused, frame.depth,
            None if bg is None else bg.depth, frame.T_world_camera,
            1.0 if label.accepted else config.consensus.rejected_weight, label.accepted,
        )  # fmt: skip
        rounds.setdefault(c.pass_name, []).append((scores[-1], view, gt, fused))
    T_world_box = np.linalg.inv(model.T_workcell_world)
    for members in rounds.values():
        result = round_consensus(
            [m[1] for m in members], session.intrinsics, T_world_box, model.keep_box,
            config.consensus,
        )  # fmt: skip
        for (score, _, gt, _), mask, st in zip(members, result.masks, result.stats, strict=True):
            score.iou["consensus"], score.f["consensus"] = iou_f(mask, gt)
            score.consensus_ms = result.round_stats["ms"] / len(members)
            score.agreement = st["agreement"]
            _, score.accepted_consensus, _, _ = consensus_quality(
                score.quality, score.accepted, score.reason, st["agreement"], config,
                st["judged"], st["pixels_before"],
            )  # fmt: skip
    return scores


def bench_accuracy(
    seed: int = 0,
    seeds: int = 2,
    conditions: list[str] | None = None,
    objects: list[str] | None = None,
    grid: str = "five",
    config: LabelerConfig | None = None,
    workdir: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> AccuracyResult:
    """Generate `seeds` x conditions sessions (seeds seed, seed+1, ...), label, score."""
    config = config or LabelerConfig()
    conditions = list(conditions or CONDITIONS)
    for c in conditions:
        if c not in CONDITIONS:
            raise ValueError(f"unknown condition {c!r}; known: {', '.join(CONDITIONS)}")
    objects = list(objects or benchmark_objects())
    seed_list = [seed + i for i in range(seeds)]
    result = AccuracyResult(seed_list)
    gen = lab = 0.0
    with tempfile.TemporaryDirectory(prefix="robolabel-bench-", dir=workdir) as tmp:
        for s in seed_list:
            for ci, cond in enumerate(conditions):
                out = Path(tmp) / f"seed{s}-{ci}"
                if progress:
                    progress(f"seed {s}: {cond}: collecting {len(objects)} rounds")
                t = time.perf_counter()
                make_session(out, cond, s * 100 + ci, objects, grid)
                gen += time.perf_counter() - t
                if progress:
                    progress(f"seed {s}: {cond}: labeling")
                t = time.perf_counter()
                result.frames += score_session(out, cond, s, config)
                lab += time.perf_counter() - t
    result.seconds = {"collect": round(gen, 1), "label_and_score": round(lab, 1)}
    return result


def check_targets(result: AccuracyResult) -> list[str]:
    """The issue's accuracy targets that the result misses (empty = all met)."""
    misses = []
    rows = result.rows()
    for r in rows:
        if r["group"] == "all" and r["iou_fused"] < 0.95:
            misses.append(f"fused mean IoU over all frames {r['iou_fused']:.3f} < 0.95")
        if r["group"] != "all" and r["iou_fused"] < 0.90:
            misses.append(f"{r['name']}: fused IoU {r['iou_fused']:.3f} < 0.90")
        best_single = max(r["iou_2d"], r["iou_3d"])
        if r["iou_fused"] < best_single:
            misses.append(
                f"{r['name']}: fused {r['iou_fused']:.3f} < a single pipeline {best_single:.3f}"
            )
        if r["name"] in ("thin", "no_depth", "background moved"):
            weaker = min(r["iou_2d"], r["iou_3d"])
            if r["iou_fused"] < weaker + 0.05:
                misses.append(
                    f"{r['name']}: fused {r['iou_fused']:.3f} not 0.05 above the weaker {weaker:.3f}"
                )
        if r["name"] in ("thin", "no_depth") and r["iou_consensus"] < 0.95:
            misses.append(f"{r['name']}: consensus IoU {r['iou_consensus']:.3f} < 0.95")
        if r["iou_consensus"] < 0.93:
            misses.append(f"{r['name']}: consensus IoU {r['iou_consensus']:.3f} < 0.93")
    q = result.quality_score()
    c = q["consensus"]
    # the rejection figures, per view and after the round consensus
    for fig, bad, good in (
        (q, "quality score rejects {:.0%} of frames with IoU < 0.8 (need >= 80%)",
         "quality score rejects {:.0%} of frames with IoU >= 0.9 (need <= 10%)"),
        (c, "after the consensus, {:.0%} of frames with IoU < 0.8 rejected (need >= 80%)",
         "after the consensus, {:.0%} of frames with IoU >= 0.9 rejected (need <= 10%)"),
    ):  # fmt: skip
        if fig["bad_rejected"] is not None and fig["bad_rejected"] < 0.8:
            misses.append(bad.format(fig["bad_rejected"]))
        if fig["good_rejected"] is not None and fig["good_rejected"] > 0.1:
            misses.append(good.format(fig["good_rejected"]))
    if c["accepted_share"] is not None and c["accepted_share"] <= c["accepted_share_per_view"]:
        misses.append(
            f"the consensus accepts {c['accepted_share']:.1%} of frames, not more than the "
            f"per-view labels' {c['accepted_share_per_view']:.1%}"
        )
    return misses
