"""The round consensus of a labels run: once every view of a round is labeled, fuse the
views' labels (labeler.consensus) and rewrite them.

    why = skip_reason(session, config)                 # None: the consensus runs on its rounds
    record = finish_round(session, pass_name, backgrounds, config, run_dir)
    record = finish_round(..., held=labels, group=group)   # labels not written yet (relabel)

Two orders, each keeping every visible label.json whole and the run resumable:
- `robolabel label`: each view's per-view label is written as labeled (labeler.run.
  build_label, LabelFiles.write); finish_round removes the round's marker
  (labels/<run>/<pass>/consensus.json), reads the round's labels, rewrites each view's
  mask.png and label.json (atomically, label.json last, with a "consensus" record: pixels
  before/after, agreement) and writes the marker last. A label of a round whose marker is
  missing is not current (labeler.run.label_is_current), so a run killed mid-consensus
  relabels that round whole.
- the batch relabeler: the round's labels are held in memory (`held`), corrected, and staged
  with the marker in one DurableGroup: the caller's commit makes the round's final labels
  visible at once, and none is written twice.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from datasets.atomic import DurableGroup, atomic_write_json, json_bytes
from datasets.errors import SessionError
from datasets.labels import VALID_DEPTH, valid_depth_record
from datasets.png import encode_png, read_png
from datasets.session import Capture, Session
from labeler.config import LabelerConfig, canonical_json, config_hash
from labeler.consensus import ConsensusView, round_consensus
from labeler.errors import LabelError
from labeler.label_files import LABEL_JSON, LabelFiles
from labeler.quality import LOW_QUALITY
from labeler.session_backgrounds import SessionBackgrounds

MARKER = "consensus.json"


def skip_reason(session: Session, config: LabelerConfig) -> str | None:
    """Why the session's rounds get no consensus, or None when they do."""
    if not config.consensus.enabled:
        return "turned off (--no-consensus or [label.consensus] enabled = false)"
    if not session.camera_poses_known:
        return "the session has no camera poses: its views cannot be placed in one frame"
    if session.workcell_pose is None:
        return "the session has no workcell pose: no interior box to carve"
    if session.has_clutter_rounds():
        return "a clutter session: its rounds get instance labels (labeler.clutter)"
    return None


def round_captures(session: Session, pass_name: str) -> list[Capture]:
    return [c for c in session.object_captures() if c.pass_name == pass_name]


def marker_path(session: Session, pass_name: str, run_dir: Path) -> Path:
    return session.labels_root() / run_dir.name / pass_name / MARKER


def _round_digest(session: Session, pass_name: str, config: LabelerConfig) -> str:
    """What the round's consensus depends on: the config and every view's frame sha256."""
    views = [
        [c.view, c.sha256.get("color", ""), c.sha256.get("depth", "")]
        for c in round_captures(session, pass_name)
    ]
    return hashlib.sha256(canonical_json([config_hash(config), views]).encode()).hexdigest()


def marker_is_current(
    session: Session, pass_name: str, config: LabelerConfig, run_dir: Path
) -> bool:
    path = marker_path(session, pass_name, run_dir)
    try:
        return json.loads(path.read_text()).get("digest") == _round_digest(
            session, pass_name, config
        )
    except (FileNotFoundError, json.JSONDecodeError, AttributeError):
        return False


def _ramp(x: float, lo: float, hi: float) -> float:
    return float(np.clip((x - lo) / (hi - lo), 0.0, 1.0)) if hi > lo else float(x >= hi)


def edge_allowance(pixels: int, edge_px: float) -> float:
    """The IoU that an outline edge_px off leaves a compact mask of `pixels` (4 sqrt(n) of
    its n pixels lie on its edge), at least 0.5: at half a pixel ~0.87 for a 250-pixel
    die, ~0.99 for a box of 20,000 pixels."""
    if pixels <= 0 or edge_px <= 0:
        return 1.0
    return max(0.5, 1.0 - edge_px * 4.0 * math.sqrt(pixels) / pixels)


def confirmable(pixels: int, edge_px: float, confirm_agreement: float) -> bool:
    """Whether the round can vouch for a mask of `pixels` (one its own score rejected): only
    when an outline edge_px off moves its IoU (4 sqrt(n) of its n pixels on the edge) by
    less than the margin a confirmation leaves, 1 - confirm_agreement: from
    (4 edge_px / (1 - confirm_agreement))^2 pixels on (400 at 0.5 px and 0.9). A smaller
    mask agrees with the consensus within its own outline error, good or not. pixels <= 0
    (not known): confirmable."""
    margin = 1.0 - confirm_agreement
    if pixels <= 0 or edge_px <= 0:
        return True
    return margin > 0 and pixels >= round((4.0 * edge_px / margin) ** 2, 6)


def consensus_quality(
    quality: float,
    accepted: bool,
    reason: str | None,
    agreement: float,
    config: LabelerConfig,
    judged: bool = True,
    pixels: int = 0,
) -> tuple[float, bool, str | None, float]:
    """(quality, accepted, reason, factor) of a view after its round's consensus: the
    per-view quality times a ramp of the view's agreement with the consensus; an accepted
    view that falls below min_quality is rejected with that reason. A view the quality
    score rejected for weak evidence (not bad input, not an empty mask: quality at least
    confirm_min_quality) whose mask the round's consensus confirms (agreement at least
    confirm_agreement) is accepted, its quality raised to that agreement: the other views
    saw the same object there; but not a mask too small for its agreement to tell
    (confirmable). Any other rejected view stays rejected, and a view the round
    did not judge (judged False: no consensus to compare with) keeps its own verdict.
    pixels: the view's mask pixels; the agreement is read against what an outline
    consensus.edge_px off would leave a compact mask of that size (edge_allowance)."""
    if not judged:
        return round(float(quality), 4), accepted, reason, 1.0
    c = config.consensus
    agreement = min(1.0, float(agreement) / edge_allowance(pixels, c.edge_px))
    factor = _ramp(agreement, c.agreement_floor, c.agreement_full)
    q = round(float(quality) * factor, 4)
    if (
        not accepted
        and (reason or "").startswith(LOW_QUALITY)
        and quality >= c.confirm_min_quality
        and agreement >= c.confirm_agreement
        and confirmable(pixels, c.edge_px, c.confirm_agreement)
    ):
        return max(q, round(float(agreement), 4)), True, None, factor
    if accepted and q < config.quality.min_quality:
        return (
            q,
            False,
            (
                f"{LOW_QUALITY} {q:.2f} < {config.quality.min_quality}: the round's other views "
                f"disagree with this view's mask (agreement {agreement:.2f})"
            ),
            factor,
        )
    return q, accepted, reason, factor


def _read_label(
    session: Session,
    capture: Capture,
    run_dir: Path,
    depths: dict[tuple[str, int], np.ndarray] | None,
) -> LabelFiles:
    """A view's written label, for its rewrite: label.json, and the decoded mask and depth
    when the view has a mask and a pose (the depth from `depths` when the caller has it).
    LabelError when label.json is missing or a file unreadable."""
    folder = session.label_dir(run_dir.name, capture)
    try:
        label = LabelFiles(folder, json.loads((folder / LABEL_JSON).read_text()))
    except (FileNotFoundError, json.JSONDecodeError):
        raise LabelError(
            f"{folder / LABEL_JSON}: missing or unreadable; label the round before its consensus"
        ) from None
    if (folder / "mask.png").is_file() and capture.T_world_camera is not None:
        try:
            label.mask = read_png(folder / "mask.png", "mask")
            label.depth = (depths or {}).get(capture.key)
            if label.depth is None:
                label.depth = session.read_depth(capture)
        except SessionError as e:
            raise LabelError(f"consensus of {capture.pass_name}: {e}") from None
    return label


def finish_round(
    session: Session,
    pass_name: str,
    backgrounds: SessionBackgrounds,
    config: LabelerConfig,
    run_dir: Path,
    depths: dict[tuple[str, int], np.ndarray] | None = None,
    held: dict[tuple[str, int], LabelFiles] | None = None,
    group: DurableGroup | None = None,
) -> dict[str, Any]:
    """Run the consensus of one round, rewrite its views' labels, write the marker; returns
    the marker's record. A view's label is the caller's in `held` (labeled, not written
    yet: it is written here, corrected), else read from the run (LabelError when missing:
    label the round first). depths: decoded depth images by capture key, where the caller
    has them (others are read). group: every write staged in it, the marker last; the
    caller's commit makes the round visible at once."""
    marker = marker_path(session, pass_name, run_dir)
    if group is not None:
        group.remove(marker)  # from here on the round is not current until the marker is back
    else:
        with contextlib.suppress(FileNotFoundError):
            marker.unlink()
    caps = round_captures(session, pass_name)
    cfg = config.consensus
    views, records, used = [], [], []
    for c in caps:
        label = (held or {}).get(c.key) or _read_label(session, c, run_dir, depths)
        if label.mask is None or c.T_world_camera is None:
            records.append((label, None))
            continue  # a view without a mask (bad input, no pose) keeps its label
        try:
            bg_depth = backgrounds.depth(c.view, c.T_world_camera)
        except SessionError as e:
            raise LabelError(f"consensus of {pass_name}: {e}") from None
        accepted = bool(label.doc.get("accepted"))
        weight = 1.0 if accepted else cfg.rejected_weight
        views.append(
            ConsensusView(label.mask > 0, label.depth, bg_depth, c.T_world_camera, weight, accepted)
        )
        records.append((label, len(views) - 1))
        used.append(c.view)
    model = backgrounds.model(caps[0].view) if caps else None
    result = None
    why = None
    if len(views) < cfg.min_views:
        why = f"{len(views)} views with a mask and a pose (need >= {cfg.min_views})"
    elif model is None:
        why = "no background model: no interior box to carve"
    else:
        T_world_box = np.linalg.inv(model.T_workcell_world)
        result = round_consensus(views, session.intrinsics, T_world_box, model.keep_box, cfg)
    for label, i in records:
        rec = label.doc
        if result is None or i is None:
            rec["consensus"] = {"ran": False, "why": why or "the view has no mask or no pose"}
        else:
            st = dict(result.stats[i])
            st["ran"] = True
            st["views"] = len(views)
            new = result.masks[i]
            q, acc, why_q, factor = consensus_quality(
                rec.get("quality", 0.0), bool(rec.get("accepted")), rec.get("reason"),
                st["agreement"], config, st["judged"], st["pixels_before"],
            )  # fmt: skip
            st["quality_factor"] = round(factor, 3)
            st["confirmed"] = acc and not rec.get("accepted")  # accepted by the round
            if st["added"] or st["removed"]:
                new_u8 = new.astype(np.uint8)
                mask_png = encode_png(new_u8)
                label.files["mask.png"] = mask_png
                rec[VALID_DEPTH] = valid_depth_record(mask_png, new_u8, views[i].depth)
                for obj in rec.get("objects", []):
                    if obj.get("value") == 1:
                        obj["pixels"] = int(new.sum())
            rec["quality"], rec["accepted"], rec["reason"] = q, acc, why_q
            rec["consensus"] = st
        label.write(group)
    record = {
        "pass": pass_name,
        "digest": _round_digest(session, pass_name, config),
        "ran": result is not None,
        "why": why,
        "views": used,
        "round": None if result is None else result.round_stats,
    }
    if group is not None:
        group.stage(marker, json_bytes(record), mark=True)
    else:
        atomic_write_json(marker, record)
    return record
