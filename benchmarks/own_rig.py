"""`robolabel bench accuracy --own-rig`: simulated sessions labeled as a user's own rig would be.

For each condition of `bench accuracy` a shelf-bin session is collected in the simulator (the
same placement seed for every condition, so the rows differ only by the sensor), then written
as the plain folder a user brings (`import images`: NAME.color.png / NAME.depth.png, the
empty workcell in background/, camera.json with the intrinsics and lens distortion only: no
camera poses, no workcell), imported, labeled with the default config and scored against the
simulator's exact masks. This is the robustness check of issue 10: what the labeler does with
only what a real pair of frames provides (a camera-frame background model per view, the
workcell the recess under the image center within the background's surface, no round
consensus).
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from benchmarks.accuracy import CONDITIONS, MIN_VISIBLE_PX, iou_f, make_session
from datasets.importers.images import import_images
from datasets.labels import open_run
from datasets.png import depth_to_png16
from datasets.session import BACKGROUND, Session
from labeler.run import label_session

# plain and textured boxes, no depth (black foam, a transparent bottle), thin, small, specular
OWN_RIG_OBJECTS = [
    "cracker_box",
    "black_foam_block",
    "water_bottle",
    "envelope",
    "dice",
    "soda_can",
]
# issue 10: "a clean simulated pair exported that way reaches fused IoU >= 0.93"; every other
# condition is held to the accuracy benchmark's row floor
TARGET_NOMINAL, TARGET_ROW = 0.93, 0.90
DEPTH_SCALE = 0.0001  # 0.1 mm per unit: the simulator's depth survives the PNG unchanged


def write_own_rig_folder(session: Session, folder: Path) -> dict[str, tuple[str, int]]:
    """Write a session's object frames, each with its view's background frame (where the
    background pass has one), as a user's own-rig folder (see `datasets.importers.images`):
    intrinsics and distortion only.
    Returns frame NAME -> the capture key (pass, view) it came from."""
    (folder / "background").mkdir(parents=True)
    K = session.intrinsics
    camera = {"width": K.width, "height": K.height, "K": K.K.tolist(), "depth_scale": DEPTH_SCALE}
    if any(K.dist):
        camera["dist"] = list(K.dist)
    (folder / "camera.json").write_text(json.dumps(camera))
    names = {}
    for c in session.object_captures():
        name = f"{c.pass_name}-view-{c.view:02d}"
        names[name] = c.key
        pairs = [(folder, c)]
        if session.has(BACKGROUND, c.view):  # else the frame is labeled without (and says so)
            pairs.append((folder / "background", session.background(c.view)))
        for where, capture in pairs:
            frame = session.read_frame(capture)
            bgr = cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR)
            cv2.imwrite(str(where / f"{name}.color.png"), bgr)
            cv2.imwrite(str(where / f"{name}.depth.png"), depth_to_png16(frame.depth, DEPTH_SCALE))
    return names


def label_as_own_rig(sim: Session, folder: Path) -> tuple[Any, list[tuple[Any, np.ndarray, str]]]:
    """Write a simulated session as an own-rig folder, import and label it as a user would
    (default config, no overlays): the run's summary and, per labeled frame, (LabeledFrame,
    the simulator's truth mask, the name of the object the simulator placed)."""
    names = write_own_rig_folder(sim, folder / "rig")
    own = Session.open(import_images(folder / "rig", folder / "own"))
    summary = label_session(own.path, run="r", overlays=False)
    frames = own.meta["source"]["frames"]
    out = []
    for lf in open_run(own, "r").frames():
        capture = sim.get(*names[frames[str(lf.view)]])
        placed = sim.round_info(capture.pass_name)["objects"]
        out.append((lf, sim.read_gt_mask(capture) > 0, placed[0]["name"] if placed else "?"))
    return summary, out


@dataclass
class OwnRigScore:
    condition: str
    object: str
    view: int
    gt_pixels: int
    iou: float
    accepted: bool

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class OwnRigResult:
    seed: int
    objects: list[str]
    conditions: list[str]
    frames: list[OwnRigScore] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)

    def rows(self) -> dict[str, dict[str, Any]]:
        """Per condition: mean and worst IoU, share accepted, mean IoU per object."""
        out = {}
        for cond in self.conditions:
            sel = [s for s in self.frames if s.condition == cond and s.gt_pixels >= MIN_VISIBLE_PX]
            ious = [s.iou for s in sel]
            out[cond] = {
                "mean_iou": float(np.mean(ious)) if sel else None,
                "min_iou": float(np.min(ious)) if sel else None,
                "frames": len(sel),
                "accepted": float(np.mean([s.accepted for s in sel])) if sel else None,
                "objects": {
                    o: float(np.mean([s.iou for s in sel if s.object == o]))
                    for o in self.objects
                    if any(s.object == o for s in sel)
                },
            }
        return out

    def to_dict(self) -> dict[str, Any]:
        rows = self.rows()
        scored = [s.iou for s in self.frames if s.gt_pixels >= MIN_VISIBLE_PX]
        return {
            "own_rig.mean_iou": float(np.mean(scored)) if scored else None,
            **{f"own_rig.{c}.mean_iou": r["mean_iou"] for c, r in rows.items()},
            "own_rig": rows,
            "seed": self.seed,
            "objects": self.objects,
            "seconds": self.seconds,
            "misses": check_own_rig_targets(self),
            "frames": [s.to_dict() for s in self.frames],
        }


def check_own_rig_targets(result: OwnRigResult) -> list[str]:
    """The targets the result misses (empty = all met): nominal >= 0.93, every row >= 0.90."""
    misses = []
    for cond, row in result.rows().items():
        floor = TARGET_NOMINAL if cond == "nominal" else TARGET_ROW
        if row["mean_iou"] is None or row["mean_iou"] < floor:
            misses.append(f"{cond}: mean IoU {row['mean_iou']} < {floor}")
    return misses


def bench_own_rig(
    seed: int = 0,
    conditions: list[str] | None = None,
    objects: list[str] | None = None,
    grid: str = "five",
    workdir: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> OwnRigResult:
    """Per condition: collect one round per object, label it as an own rig, score each frame."""
    conditions = list(conditions or CONDITIONS)
    objects = list(objects or OWN_RIG_OBJECTS)
    result = OwnRigResult(seed, objects, conditions)
    gen = lab = 0.0
    with tempfile.TemporaryDirectory(prefix="robolabel-own-rig-", dir=workdir) as tmp:
        for i, cond in enumerate(conditions):
            if progress:
                progress(f"{cond}: collecting {len(objects)} rounds")
            t = time.perf_counter()
            sim = Session.open(make_session(Path(tmp) / f"sim{i}", cond, seed, objects, grid))
            gen += time.perf_counter() - t
            if progress:
                progress(f"{cond}: labeling as an own rig (intrinsics only)")
            t = time.perf_counter()
            _, labeled = label_as_own_rig(sim, Path(tmp) / f"own{i}")
            for lf, gt, obj in labeled:
                mask = lf.mask() > 0 if lf.has_mask else np.zeros_like(gt)
                result.frames.append(
                    OwnRigScore(cond, obj, lf.view, int(gt.sum()), iou_f(mask, gt)[0], lf.accepted)
                )
            lab += time.perf_counter() - t
    result.seconds = {"collect": round(gen, 1), "label_and_score": round(lab, 1)}
    return result
