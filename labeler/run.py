"""Labels runs: label the object captures of a session into <session>/labels/<run>/.

    bgs = SessionBackgrounds(session, config)                # background frames and models
    run_dir = start_run(session, run, config, bgs)          # run.json, refuses a config change
    result = label_capture(session, capture, bgs, config, run_dir)     # idempotent per frame
    summary = label_session(session_path, run=None, config=None)       # `robolabel label`

A label is current when its label.json names the same config hash and the same input
hashes (frame and background sha256 from the journal, the background model's digest); such
a frame is skipped. mask.png and confidence.png are written first and label.json last, each
atomically, so a killed run leaves whole labels or none; given a DurableGroup (the batch
relabeler's), label_capture stages the three files in it and the caller's commit makes a
batch of labels durable at once (label.json still only once its PNGs are on disk). Captures and other runs are never
touched. The batch relabeler (labeler.batch) calls the same functions.

When a session's rounds have camera poses, each round's labels then get the round
consensus (labeler.round_consensus, `finish_rounds`): label_session runs it on the written
labels as soon as a round's views are labeled; the batch relabeler labels a round's views
with hold=True (build_label: files in memory, LabelFiles) and fuses them before anything
is written. A label rewritten by a consensus that was cut off is not current (see
label_is_current).
"""

from __future__ import annotations

import json
import re
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from datasets.atomic import DurableGroup, atomic_write_json
from datasets.errors import SessionError
from datasets.labels import VALID_DEPTH, valid_depth_record
from datasets.png import encode_png, read_png, write_png
from datasets.session import BACKGROUND, Capture, Session
from labeler.config import LABELER_VERSION, LabelerConfig, config_hash, method_digest
from labeler.errors import LabelError
from labeler.label import Label, label_frame
from labeler.label_files import LabelFiles
from labeler.round_consensus import finish_round, marker_is_current, skip_reason
from labeler.session_backgrounds import SessionBackgrounds

RUN_FILE = "run.json"


def default_run_name() -> str:
    return time.strftime("run-%Y%m%d-%H%M%S")


_RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def check_run_name(run: str) -> None:
    """LabelError unless `run` is a plain folder name (label and relabel share this rule)."""
    if not run or not _RUN_NAME.match(run):
        raise LabelError(
            f"expected a run name like 'run-1' (letters, digits, '.', '_' or '-'), got {run!r}"
        )


def run_dir_of(session: Session, run: str) -> Path:
    check_run_name(run)
    return session.labels_root() / run


def refuse_existing_run(session: Session, run: str) -> Path:
    """The run's folder, or LabelError when the run exists (labels runs are never overwritten)."""
    run_dir = run_dir_of(session, run)
    if (run_dir / RUN_FILE).is_file():
        raise LabelError(
            f"{run_dir} already exists; labels runs are never overwritten: choose another "
            "--run, or use `robolabel relabel` to fill in a run"
        )
    return run_dir


def start_run(
    session: Session,
    run: str,
    config: LabelerConfig,
    backgrounds: SessionBackgrounds,
    new: bool = False,
) -> Path:
    """Create the run (run.json) or reopen it. A run is tied to one config and one labeler
    method (LABELER_VERSION and method_digest): reopening it with another is refused, so
    relabeling never mixes configs or methods in one run. `new` refuses an existing run
    (`robolabel label` never overwrites one)."""
    run_dir = refuse_existing_run(session, run) if new else run_dir_of(session, run)
    digest = config_hash(config)
    record = run_dir / RUN_FILE
    if record.is_file():
        existing = json.loads(record.read_text())
        if existing.get("config_hash") != digest:
            raise LabelError(
                f"{record}: run {run!r} was made with config {existing.get('config_hash', '?')[:12]}, "
                f"this config is {digest[:12]}; use a new --run for a new config"
            )
        made = (existing.get("labeler_version"), existing.get("method_digest"))
        if made != (LABELER_VERSION, method_digest()):
            raise LabelError(
                f"{record}: run {run!r} was made by labeler {made[0] or '?'} (method "
                f"{made[1] or '?'}), this is {LABELER_VERSION} (method {method_digest()}); its "
                "labels would mix two methods: use a new --run (the default run name follows "
                "the method)"
            )
        return run_dir
    atomic_write_json(
        record,
        {
            "run": run,
            "labeler_version": LABELER_VERSION,
            "method_digest": method_digest(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "config": config.to_dict(),
            "config_hash": digest,
            "background_model": backgrounds.describe(),
        },
    )
    return run_dir


def input_hashes(
    session: Session, capture: Capture, backgrounds: SessionBackgrounds
) -> dict[str, str]:
    """sha256 of every input of a label, from the journal (no re-hashing of images)."""
    inputs = {"color": capture.sha256.get("color", ""), "depth": capture.sha256.get("depth", "")}
    bg = session.background_for(capture.pass_name, capture.view)  # nearest background pass
    if bg is not None:
        inputs["background_color"] = bg.sha256.get("color", "")
        inputs["background_depth"] = bg.sha256.get("depth", "")
    inputs["background_model"] = backgrounds.digest(capture.view)
    return inputs


def label_path(session: Session, capture: Capture, run_dir: Path) -> Path:
    return session.label_dir(run_dir.name, capture) / "label.json"


def label_is_current(
    session: Session,
    capture: Capture,
    backgrounds: SessionBackgrounds,
    config: LabelerConfig,
    run_dir: Path,
) -> bool:
    """Current: same method, config and inputs; and, when the session's rounds get a consensus,
    either still the per-view label (its round's consensus pending) or rewritten by a round
    consensus that finished (its marker current). A label rewritten by a consensus that was
    cut off is not current: it is labeled again, so the round's consensus restarts from
    per-view labels only."""
    path = label_path(session, capture, run_dir)
    if not path.is_file():
        return False
    try:
        rec = json.loads(path.read_text())
        prov = rec["provenance"]
    except (json.JSONDecodeError, KeyError, TypeError):
        return False  # unreadable label: redo it
    if (prov.get("labeler_version"), prov.get("method_digest")) != (
        LABELER_VERSION,
        method_digest(),
    ) or prov.get("config_hash") != config_hash(config):
        return False
    if prov.get("inputs") != input_hashes(session, capture, backgrounds):
        return False
    if skip_reason(session, config) is not None or (rec.get("consensus") or {}).get("pending"):
        return True
    return marker_is_current(session, capture.pass_name, config, run_dir)


@dataclass
class CaptureResult:
    pass_name: str
    view: int
    skipped: bool = False  # already current in the run
    accepted: bool = False
    quality: float = 0.0
    reason: str | None = None
    bad_input: str | None = None  # an unreadable capture file: no label written
    seconds: float = 0.0
    # stage -> [wall s, CPU s]: "read" (decoding the frame, and its background frame when
    # not cached), "label" (label_frame), "write" (encoding and writing or staging the files)
    stages: dict[str, list[float]] = field(default_factory=dict)
    held: LabelFiles | None = None  # label_capture(hold=True): the label, not written yet


def _placed(session: Session, capture: Capture) -> int:
    try:
        return max(len(session.round_info(capture.pass_name)["objects"]), 1)
    except SessionError:
        return 1


def _objects(session: Session, capture: Capture, mask: np.ndarray | None) -> list[dict[str, Any]]:
    """The objects of the mask. The labeler finds what was placed, not which placed object
    is which: with one object per round (the protocol) value 1 is that object; a round of
    several objects (imported scenes) gets one value 1 for all of them, named by all."""
    try:
        placed = session.round_info(capture.pass_name)["objects"]
    except SessionError:
        placed = []
    names = [obj.get("name", f"object-{k}") for k, obj in enumerate(placed, start=1)]
    pixels = 0 if mask is None else int(np.count_nonzero(mask == 1))
    if len(names) <= 1:
        return [{"value": 1, "name": names[0] if names else "object", "pixels": pixels}]
    return [{"value": 1, "name": "+".join(names), "names": names, "pixels": pixels}]


def build_label(
    session: Session,
    capture: Capture,
    label: Label,
    run_dir: Path,
    provenance: dict[str, Any],
    *,
    objects: list[dict[str, Any]] | None = None,
    extra: dict[str, Any] | None = None,
    depth: np.ndarray | None = None,
) -> LabelFiles:
    """The label's files, in memory: mask.png, confidence.png and label.json. objects: the
    mask's instances when the caller knows them (labeler.clutter), else the round's placed
    objects; extra: more label.json keys; depth: the frame's depth image, for label.json's
    count of each object's pixels with a depth return (datasets.labels.valid_depth_record)."""
    files = {}
    valid = {}
    if label.mask is not None:
        mask_png = encode_png(label.mask)
        files["mask.png"] = mask_png
        if depth is not None:
            valid[VALID_DEPTH] = valid_depth_record(mask_png, label.mask, depth)
    if label.confidence is not None:
        files["confidence.png"] = encode_png(label.confidence)
    doc = {
        "pass": capture.pass_name,
        "view": capture.view,
        "accepted": bool(label.accepted),
        "quality": float(label.quality),
        "reason": label.reason,
        "objects": _objects(session, capture, label.mask) if objects is None else objects,
        "stats": label.stats,
        "provenance": provenance,
        "timing_ms": {k: round(v, 3) for k, v in label.timing_ms.items()},
        **valid,
        **(extra or {}),
    }
    return LabelFiles(session.label_dir(run_dir.name, capture), doc, files, label.mask, depth)


def consensus_record(session: Session, config: LabelerConfig) -> dict[str, Any]:
    """label.json's "consensus" as the per-view label is written: skipped and why, or
    pending (labeler.round_consensus.finish_round replaces it with its figures)."""
    why = skip_reason(session, config)
    return {"ran": False, "why": why} if why else {"ran": False, "pending": True}


def label_capture(
    session: Session,
    capture: Capture,
    backgrounds: SessionBackgrounds,
    config: LabelerConfig,
    run_dir: Path,
    on_label: Callable[[Capture, Any, Label], None] | None = None,
    group: DurableGroup | None = None,
    hold: bool = False,
) -> CaptureResult:
    """Label one object capture into the run unless its label is already current.

    Unreadable capture files are reported (bad_input) and get no label, so a fixed file is
    labeled by the next run; every other problem is a rejected label with its reason.
    backgrounds: the session's background frames and models (each background frame is
    decoded once per session, not once per round, and each model built once).
    on_label(capture, frame, label): called after a label is written (overlays).
    group: stage the label's files in it (LabelFiles.write); the caller commits it.
    hold: write nothing; the label's files are result.held, for the caller to correct (the
    round consensus) and write."""
    t0 = time.perf_counter()
    result = CaptureResult(capture.pass_name, capture.view)
    if label_is_current(session, capture, backgrounds, config, run_dir):
        result.skipped = True
        prev = json.loads(label_path(session, capture, run_dir).read_text())
        result.accepted, result.quality, result.reason = (
            prev["accepted"],
            prev["quality"],
            prev["reason"],
        )
        return result
    clock = [(time.perf_counter(), time.process_time())]
    try:
        frame = session.read_frame(capture)
    except SessionError as e:
        result.bad_input = str(e)
        return result
    try:
        bg = session.background_for(capture.pass_name, capture.view)  # nearest background pass
        if bg is not None and bg.pass_name != BACKGROUND:  # a background re-capture
            background = session.read_frame(bg)
        else:
            background = backgrounds.frame(capture.view, capture.T_world_camera)
    except SessionError as e:
        result.bad_input = str(e)
        return result
    model = backgrounds.model(capture.view)
    clock.append((time.perf_counter(), time.process_time()))
    if background is None and config.require_background_frame and model is not None:
        label = Label(
            None, None, False, 0.0, f"no background frame of view-{capture.view:02d} in the session"
        )
    else:
        label = label_frame(frame, background, model, config, objects=_placed(session, capture))
    provenance = {
        "labeler_version": LABELER_VERSION,
        "method_digest": method_digest(),
        "config_hash": config_hash(config),
        "inputs": input_hashes(session, capture, backgrounds),
    }
    clock.append((time.perf_counter(), time.process_time()))
    files = build_label(
        session, capture, label, run_dir, provenance,
        extra={"consensus": consensus_record(session, config)}, depth=frame.depth,
    )  # fmt: skip
    if hold:
        result.held = files
    else:
        files.write(group)
    clock.append((time.perf_counter(), time.process_time()))
    for name, a, b in zip(("read", "label", "write"), clock, clock[1:], strict=False):
        result.stages[name] = [b[0] - a[0], b[1] - a[1]]
    if on_label is not None:
        on_label(capture, frame, label)
    result.accepted, result.quality, result.reason = label.accepted, label.quality, label.reason
    result.seconds = time.perf_counter() - t0
    return result


@dataclass
class RunSummary:
    session: Path
    run: str
    run_dir: Path
    results: list[CaptureResult] = field(default_factory=list)
    seconds: float = 0.0
    overlays: Path | None = None  # labels/<run>/overlays/ (one contact sheet per pass)
    consensus: dict[str, Any] = field(default_factory=dict)  # finish_rounds' figures

    @property
    def labeled(self) -> int:
        return sum(not r.skipped and r.bad_input is None for r in self.results)

    @property
    def accepted(self) -> int:
        return sum(r.accepted for r in self.results if r.bad_input is None)

    @property
    def rejected(self) -> list[CaptureResult]:
        return [r for r in self.results if r.bad_input is None and not r.accepted]

    @property
    def bad_inputs(self) -> list[CaptureResult]:
        return [r for r in self.results if r.bad_input is not None]

    def reasons(self) -> Counter:
        return Counter(r.reason for r in self.rejected)


def label_session(
    session_path: Path,
    run: str | None = None,
    config: LabelerConfig | None = None,
    on_frame: Callable[[CaptureResult, int, int], None] | None = None,
    overlays: bool = True,
) -> RunSummary:
    """Label every object capture of a session into a NEW run (never overwriting one);
    with `overlays`, one contact sheet per pass in labels/<run>/overlays/. A clutter
    session's rounds are labeled by labeler.clutter (instances, round by round)."""
    from labeler.clutter import is_clutter_session, label_clutter_round

    t0 = time.perf_counter()
    session = Session.open(Path(session_path))
    config = config or LabelerConfig()
    captures = session.object_captures()
    if not captures:
        raise LabelError(f"{session.path}: the session has no object captures to label")
    run = run or default_run_name()
    refuse_existing_run(session, run)  # before the (slow) model build
    backgrounds = SessionBackgrounds(session, config)
    run_dir = start_run(session, run, config, backgrounds, new=True)
    summary = RunSummary(session.path, run, run_dir)
    sheets = OverlaySheets(run_dir / OVERLAYS) if overlays else None
    depths: dict[tuple[str, int], np.ndarray] = {}  # this round's decoded depth images
    # a round's contact-sheet tiles (thumbnails) wait for its consensus: a sheet shows the
    # labels as the run holds them
    tiles: dict[str, list[tuple[Capture, np.ndarray, Label]]] = {}

    def on_label(capture: Capture, frame: Any, label: Label) -> None:
        depths[capture.key] = frame.depth
        if sheets is not None:
            tiles.setdefault(capture.pass_name, []).append(
                (capture, sheets.thumbnail(frame), label)
            )

    def flush(passes: list[str]) -> None:
        if sheets is None:
            return
        for pass_name in passes:
            for capture, small, label in tiles.pop(pass_name, []):
                sheets.add_tile(capture, small, _as_written(session, run_dir, capture, label))

    why = skip_reason(session, config)
    consensus: dict[str, Any] = (
        {"skipped": why} if why else {"rounds": 0, "seconds": 0.0, "cpu_s": 0.0}
    )

    def add(done: dict[str, Any]) -> None:
        for k in ("rounds", "seconds", "cpu_s"):
            if k in consensus:
                consensus[k] = round(consensus[k] + done.get(k, 0), 3)

    if is_clutter_session(session):  # round by round: each is labeled on top of the last
        for pass_name in session.round_passes():
            for result in label_clutter_round(
                session, pass_name, backgrounds, config, run_dir,
                on_label=None if sheets is None else sheets.add,
            ):  # fmt: skip
                summary.results.append(result)
                if on_frame is not None:
                    on_frame(result, len(summary.results), len(captures))
        captures = []
    for i, capture in enumerate(captures, start=1):
        result = label_capture(session, capture, backgrounds, config, run_dir, on_label)
        summary.results.append(result)
        last = i == len(captures) or captures[i].pass_name != capture.pass_name
        if last and why is None:  # the round's views are labeled: its consensus, now
            add(finish_rounds(session, backgrounds, config, run_dir, summary.results,
                              passes=[capture.pass_name], depths=depths))  # fmt: skip
        if last:  # the round's labels are as the run keeps them (its consensus ran)
            depths.clear()
            flush([capture.pass_name])
        if on_frame is not None:
            on_frame(result, i, len(captures))
    if why is None:  # rounds whose captures were not contiguous in the journal (a resume)
        add(finish_rounds(session, backgrounds, config, run_dir, summary.results))
    summary.consensus = consensus
    if sheets is not None:
        summary.overlays = sheets.write()
    summary.seconds = time.perf_counter() - t0
    return summary


def finish_rounds(
    session: Session,
    backgrounds: SessionBackgrounds,
    config: LabelerConfig,
    run_dir: Path,
    results: list[CaptureResult] | None = None,
    passes: list[str] | None = None,
    depths: dict[tuple[str, int], np.ndarray] | None = None,
) -> dict[str, Any]:
    """The round consensus of every round (of `passes`, default all) whose consensus is not
    current (all its views labeled first); depths: decoded depth images by capture key, to
    save decoding them again. Updates `results` (accepted, quality, reason) from the
    rewritten labels. Returns {"rounds": n, "seconds": s, "cpu_s": s} or {"skipped": why}."""
    why = skip_reason(session, config)
    if why is not None:
        return {"skipped": why}
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    todo = (
        passes if passes is not None else sorted({c.pass_name for c in session.object_captures()})
    )
    for pass_name in todo:
        if marker_is_current(session, pass_name, config, run_dir):
            continue
        finish_round(session, pass_name, backgrounds, config, run_dir, depths)
        n += 1
    for r in results or []:
        if passes is not None and r.pass_name not in passes:
            continue
        p = run_dir / r.pass_name / f"view-{r.view:02d}" / "label.json"
        if r.bad_input is None and p.is_file():
            rec = json.loads(p.read_text())
            r.accepted, r.quality, r.reason = rec["accepted"], rec["quality"], rec["reason"]
    return {
        "rounds": n,
        "seconds": round(time.perf_counter() - t0, 3),
        "cpu_s": round(time.process_time() - c0, 3),
    }


def _as_written(session: Session, run_dir: Path, capture: Capture, label: Label) -> Label:
    """The label as the run holds it once its round's consensus ran: the verdict from its
    label.json, the mask from its mask.png where the consensus changed it."""
    path = label_path(session, capture, run_dir)
    if label.mask is None or not path.is_file():
        return label
    rec = json.loads(path.read_text())
    mask = label.mask
    st = rec.get("consensus") or {}
    if st.get("added") or st.get("removed"):
        mask = read_png(path.parent / "mask.png", "mask")
    return replace(
        label, mask=mask, accepted=rec["accepted"], quality=rec["quality"], reason=rec["reason"]
    )


OVERLAYS = "overlays"


class OverlaySheets:
    """One contact sheet per pass: every view's frame with its mask tinted over it (red
    border and caption when rejected), written to labels/<run>/overlays/<pass>.png.
    label_session adds a round's tiles once its consensus ran, with the labels as the run
    holds them (_as_written)."""

    TILE_WIDTH = 256

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.tiles: dict[str, list[tuple[int, np.ndarray, str]]] = {}

    def thumbnail(self, frame: Any) -> np.ndarray:
        from datasets.overlay import thumbnail

        return thumbnail(frame.color, self.TILE_WIDTH)

    def add(self, capture: Capture, frame: Any, label: Label) -> None:
        self.add_tile(capture, self.thumbnail(frame), label)

    def add_tile(self, capture: Capture, small: np.ndarray, label: Label) -> None:
        """The tile of a frame whose thumbnail (self.thumbnail) is `small`."""
        from datasets.overlay import REJECTED_RGB, frame_border, overlay

        if label.mask is not None:
            h, w = small.shape[:2]
            m = cv2.resize(label.mask, (w, h), interpolation=cv2.INTER_NEAREST)
            c = None
            if label.confidence is not None:
                c = cv2.resize(label.confidence, (w, h), interpolation=cv2.INTER_NEAREST)
            small = overlay(small, m, c)
        caption = f"view-{capture.view:02d} q={label.quality:.2f}"
        if not label.accepted:
            small = frame_border(small, REJECTED_RGB)
            caption += " REJECTED"
        self.tiles.setdefault(capture.pass_name, []).append((capture.view, small, caption))

    def write(self) -> Path | None:
        from datasets.overlay import contact_sheet

        if not self.tiles:
            return None
        for pass_name, tiles in self.tiles.items():
            tiles.sort(key=lambda t: t[0])
            cols = 5 if len(tiles) > 4 else len(tiles)
            sheet = contact_sheet([t[1] for t in tiles], cols, [t[2] for t in tiles])
            write_png(self.folder / f"{pass_name}.png", sheet)
        return self.folder
