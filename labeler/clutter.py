"""Clutter rounds (collect --clutter): one new object per round, added to the scene the
previous round left, so each round's background is the previous round.

Per view of a round:
- the first round is labeled as any round (against the empty workcell's background frame
  and model); its object is instance 1;
- a later round is labeled against the previous round's frame of the same view, the 2D
  pipeline (registration, HSV and depth differencing) over the workcell interior's image:
  what changed, less the pieces with no nearer surface and no clear colour change (the
  sensor noise of what was there, see supported()), is the new object, value k = its
  number in round.json. Pixels of earlier
  objects it now covers are handed over to it; every earlier object keeps the rest of its
  previous visible mask (read from the previous round's label in the same run);
- evidence that an earlier object was removed or moved: pixels whose depth now lies
  farther than in the previous round (an added object can only bring surfaces nearer).
  A view with a large such region (GONE_FRAC of the image) is rejected with that reason,
  and so is the whole round when GONE_VIEWS of its views show it. The next round goes on
  from the scene as it now is (the receded pixels leave their instance).

label.json lists every instance (value, name, pixels, placed_pixels: its pixels in the
round it was added, occlusion: 1 - pixels / placed_pixels) and a "clutter" record.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from datasets.errors import SessionError
from datasets.png import read_png
from datasets.session import BACKGROUND, Capture, Session, view_dir
from labeler.config import LABELER_VERSION, LabelerConfig, config_hash, method_digest
from labeler.label import Label, label_frame
from labeler.roi import project_roi
from labeler.run import CaptureResult, build_label
from labeler.session_backgrounds import SessionBackgrounds
from robot_io.types import RGBDFrame

GONE_FRAC = 0.003  # share of the image whose depth receded: an earlier object was disturbed
GONE_VIEWS = 1 / 3  # share of a round's views showing it: the whole round is rejected
GONE_MIN_M = 0.01  # depth must recede by at least this much (and 3 sigma of the noise)
SUPPORT_PX = 30  # evidence pixels a piece of the changed region needs (see supported())
SUPPORT_COLOR = 40  # a clear colour change: this much in one RGB channel (0..255)
GONE_SHARE = 0.5  # an earlier instance that lost this share of its pixels so is dropped whole


def is_clutter_session(session: Session) -> bool:
    """Whether the session's rounds were collected with --clutter (round.json records it)."""
    return session.has_clutter_rounds()


@dataclass
class Before:
    """What one view of a clutter round was added to: the previous round's label in this
    run. instances / confidence: (H, W) uint8; placed: value -> pixels of that instance in
    the round it was added; digest: sha256 of the previous mask.png."""

    instances: np.ndarray
    confidence: np.ndarray
    placed: dict[int, int]
    digest: str


def previous_label(session: Session, run_dir: Path, pass_name: str, view: int) -> Before | None:
    """The label of `pass_name`'s `view` in this run, as the next round's starting scene;
    None when it has none (or it is unreadable)."""
    d = run_dir / pass_name / view_dir(view)
    try:
        label = json.loads((d / "label.json").read_text())
        data = (d / "mask.png").read_bytes()
        mask = read_png(d / "mask.png", "mask")
        conf = read_png(d / "confidence.png", "confidence")
    except (OSError, ValueError, SessionError):
        return None
    placed = {int(o["value"]): int(o.get("placed_pixels", 0)) for o in label.get("objects", [])}
    return Before(mask, conf, placed, hashlib.sha256(data).hexdigest())


def receded(frame: RGBDFrame, before: RGBDFrame, roi: np.ndarray, cfg: LabelerConfig) -> np.ndarray:
    """(H, W) bool: pixels inside `roi` whose depth lies farther than in `before` by more
    than GONE_MIN_M and 3 sigma of the depth noise (both valid), opened by 5 x 5 so that
    edge noise does not count."""
    z1, z0 = frame.depth, before.depth
    a, b = cfg.pipeline2d.depth_noise_a, cfg.pipeline2d.depth_noise_b
    thr = np.maximum(GONE_MIN_M, 3.0 * (a + b * z0 * z0))
    m = (z1 > 0) & (z0 > 0) & roi & (z1 - z0 > thr)
    return cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)) > 0


def supported(
    added: np.ndarray, frame: RGBDFrame, before: RGBDFrame, cfg: LabelerConfig
) -> np.ndarray:
    """(H, W) bool: the parts of the changed region `added` that can be the new object: its
    8-connected pieces holding at least SUPPORT_PX pixels of evidence, a pixel being
    evidence where its surface came nearer (by 3 sigma of the depth noise) or its colour
    changed clearly. Pieces without such evidence are sensor noise of what was there (the
    random depth returns of a transparent object, the flicker of a shiny one)."""
    z1, z0 = frame.depth, before.depth
    a, b = cfg.pipeline2d.depth_noise_a, cfg.pipeline2d.depth_noise_b
    nearer = (z1 > 0) & (z0 > 0) & (z0 - z1 > 3.0 * (a + b * z0 * z0))
    diff = cv2.absdiff(frame.color, before.color).max(axis=2) > SUPPORT_COLOR
    evidence = added & (nearer | diff)
    n, lab = cv2.connectedComponents(added.astype(np.uint8), connectivity=8)
    count = np.bincount(lab[evidence], minlength=n)
    keep = count >= SUPPORT_PX
    keep[0] = False
    return keep[lab]


def largest_component(mask: np.ndarray) -> int:
    n, _, st, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    return int(st[1:, cv2.CC_STAT_AREA].max()) if n > 1 else 0


def interior_roi(frame: RGBDFrame, backgrounds: SessionBackgrounds, view: int) -> np.ndarray:
    """(H, W) bool: the workcell interior's image (the model's box at the frame's pose);
    the whole image without a model."""
    K = frame.intrinsics
    model = backgrounds.model(view)
    roi = None
    if model is not None and frame.T_world_camera is not None:
        roi = project_roi(model, frame.T_world_camera, K, np.eye(4))
    return np.ones((K.height, K.width), bool) if roi is None else roi


@dataclass
class ViewLabel:
    capture: Capture
    frame: RGBDFrame
    label: Label  # mask = the instance map
    objects: list[dict[str, Any]]
    record: dict[str, Any]
    inputs: dict[str, str]
    gone_px: int


def _inputs(session, capture, bc, before, backgrounds) -> dict[str, str]:
    """sha256 of every input of a clutter label: the frame, the capture it is compared with
    (bc), the previous round's mask (before) and the background model."""
    out = {"color": capture.sha256.get("color", ""), "depth": capture.sha256.get("depth", "")}
    if bc is not None:
        out["before_color"] = bc.sha256.get("color", "")
        out["before_depth"] = bc.sha256.get("depth", "")
    out["before_label"] = "" if before is None else before.digest
    out["background_model"] = backgrounds.digest(capture.view)
    return out


def _instances(
    inst: np.ndarray, placed: dict[int, int], names: dict[int, str], new: int
) -> list[dict[str, Any]]:
    """label.json's objects: every instance of the scene, with its pixels and occlusion."""
    counts = np.bincount(inst.ravel(), minlength=256)
    out = []
    for k in sorted(names):
        px, was = int(counts[k]), int(placed.get(k, 0))
        occ = None if not was else round(max(0.0, 1.0 - px / was), 4)
        out.append(
            {
                "value": k, "name": names[k], "pixels": px, "placed_pixels": was,
                "occlusion": occ, "new": k == new,
            }
        )  # fmt: skip
    return out


def label_view(
    session: Session,
    capture: Capture,
    backgrounds: SessionBackgrounds,
    config: LabelerConfig,
    run_dir: Path,
    info: dict[str, Any],
) -> ViewLabel | str:
    """One view of a clutter round (see the module docstring); a str is bad input."""
    clutter = info["clutter"]
    names = {int(o.get("mask_value", k)): str(o["name"]) for k, o in enumerate(info["objects"], 1)}
    new = max(names)
    before_pass = clutter.get("background", BACKGROUND)
    view = capture.view
    try:
        frame = session.read_frame(capture)
        bc = before_capture(session, capture, before_pass)
        if before_pass == BACKGROUND and (bc is None or bc.pass_name == BACKGROUND):
            background = backgrounds.frame(view, capture.T_world_camera)
        elif before_pass == BACKGROUND:  # a drift re-capture (Session.background_for)
            background = session.read_frame(bc)
        elif bc is None:
            return f"{before_pass} has no capture of {view_dir(view)} to compare with"
        else:
            background = session.read_frame(bc)
    except SessionError as e:
        return str(e)
    H, W = frame.intrinsics.height, frame.intrinsics.width
    before = None
    if before_pass != BACKGROUND:
        before = previous_label(session, run_dir, before_pass, view)
        if before is None:
            return f"{before_pass} {view_dir(view)} has no label in this run to add {names[new]} to"
    inputs = _inputs(session, capture, bc, before, backgrounds)
    record: dict[str, Any] = {"new": names[new], "value": new, "before": before_pass}
    if before is None:  # the first object: as any round, against the empty workcell
        model = backgrounds.model(view)
        if background is None and config.require_background_frame and model is not None:
            label = Label(
                None, None, False, 0.0, f"no background frame of {view_dir(view)} in the session"
            )
        else:
            label = label_frame(frame, background, model, config)
        mask = np.zeros((H, W), np.uint8) if label.mask is None else label.mask
        inst = np.where(mask > 0, new, 0).astype(np.uint8)
        conf = np.zeros((H, W), np.uint8) if label.confidence is None else label.confidence
        placed = {new: int((inst == new).sum())}
        gone_px = 0
    else:
        roi = interior_roi(frame, backgrounds, view)
        label = label_frame(frame, background, None, config, roi=roi)
        label.stats.setdefault("pipelines", {})["3d"] = {
            "ran": False,
            "why": f"clutter round: compared with {before_pass}, whose objects the background "
            "model (the empty workcell) does not hold",
        }
        gone = receded(frame, background, roi, config)
        gone_px = largest_component(gone)
        raw = np.zeros((H, W), bool) if label.mask is None else label.mask > 0
        added = supported(raw & ~gone, frame, background, config)
        inst = before.instances.copy()
        handed = np.bincount(inst[added], minlength=256)
        record["handed_over_px"] = {
            names.get(k, str(k)): int(handed[k]) for k in names if handed[k] and k != new
        }
        lost = np.bincount(inst[gone], minlength=256)
        had = np.bincount(inst.ravel(), minlength=256)
        inst[gone] = 0
        mostly = lost > GONE_SHARE * np.maximum(had, 1)  # per value: mostly gone
        mostly[0] = False
        inst[mostly[inst]] = 0  # its last slivers (edges without depth) are no object either
        inst[added] = new
        conf = before.confidence.copy()
        conf[inst == 0] = 0
        if label.confidence is not None:
            conf[added] = label.confidence[added]
        placed = {**before.placed, new: int(added.sum())}
        record["gone_px"] = gone_px
    out = Label(
        inst, conf, label.accepted, label.quality, label.reason,
        label.stats, label.timing_ms,
    )  # fmt: skip
    return ViewLabel(
        capture, frame, out, _instances(inst, placed, names, new), record, inputs, gone_px
    )


def before_capture(session: Session, capture: Capture, before_pass: str) -> Capture | None:
    """The capture a clutter round's view is compared with: the same view of the pass the
    object was added to (the nearest background pass for the first round)."""
    if before_pass == BACKGROUND:
        return session.background_for(capture.pass_name, capture.view)
    return (
        session.get(before_pass, capture.view) if session.has(before_pass, capture.view) else None
    )


def _current(capture: Capture, run_dir: Path, digest: str) -> dict[str, Any] | None:
    """The view's label.json in the run when it was made with this config, else None."""
    p = run_dir / capture.pass_name / view_dir(capture.view) / "label.json"
    if not p.is_file():
        return None
    try:
        label = json.loads(p.read_text())
    except json.JSONDecodeError:
        return None
    return label if label.get("provenance", {}).get("config_hash") == digest else None


def label_clutter_round(
    session: Session,
    pass_name: str,
    backgrounds: SessionBackgrounds,
    config: LabelerConfig,
    run_dir: Path,
    on_label=None,
) -> list[CaptureResult]:
    """Label every view of one clutter round into the run (after the round it was added
    to), then reject the views, or the round, that show an earlier object disturbed."""
    info = session.round_info(pass_name)
    captures = session.captures(pass_name)
    digest = config_hash(config)
    results: list[CaptureResult] = []
    before_pass = info["clutter"].get("background", BACKGROUND)
    done = [_current(c, run_dir, digest) for c in captures]
    if captures and all(
        d is not None and d["provenance"].get("inputs") == _inputs(
            session, c, before_capture(session, c, before_pass),
            None if before_pass == BACKGROUND else previous_label(session, run_dir, before_pass, c.view),
            backgrounds,
        )
        for c, d in zip(captures, done, strict=True)
    ):  # fmt: skip
        # current: made by this config from these inputs and the previous round's labels
        for c, d in zip(captures, done, strict=True):
            results.append(
                CaptureResult(pass_name, c.view, True, d["accepted"], d["quality"], d["reason"])
            )
        return results
    views: list[ViewLabel] = []
    for c in captures:
        t0 = time.perf_counter()
        v = label_view(session, c, backgrounds, config, run_dir, info)
        if isinstance(v, str):
            results.append(CaptureResult(pass_name, c.view, bad_input=v))
            continue
        views.append(v)
        results.append(CaptureResult(pass_name, c.view, seconds=time.perf_counter() - t0))
    H, W = session.intrinsics.height, session.intrinsics.width
    limit = GONE_FRAC * H * W
    flagged = [v.gone_px for v in views if v.gone_px >= limit]
    whole_round = bool(views) and len(flagged) >= max(1, math.ceil(GONE_VIEWS * len(views)))
    by_view = {r.view: r for r in results}
    for v in views:
        label = v.label
        if whole_round or v.gone_px >= limit:
            worst = max(flagged) / (H * W)
            label.reason = (
                f"{pass_name}: the scene changed outside the new object {v.record['new']} in "
                f"{len(flagged)} of {len(views)} views (up to {worst:.1%} of the image lies "
                f"farther than in {before_pass}): was an earlier object removed or moved? "
                "The round is rejected; the next round goes on from the scene as it is now"
            )
            label.accepted, label.quality = False, 0.0
            v.record["disturbed"] = True
        provenance = {
            "labeler_version": LABELER_VERSION,
            "method_digest": method_digest(),
            "config_hash": digest,
            "inputs": v.inputs,
        }
        build_label(
            session,
            v.capture,
            label,
            run_dir,
            provenance,
            objects=v.objects,
            extra={"clutter": v.record},
            depth=v.frame.depth,
        ).write()
        if on_label is not None:
            on_label(v.capture, v.frame, label)
        r = by_view[v.capture.view]
        r.accepted, r.quality, r.reason = label.accepted, label.quality, label.reason
    return results
