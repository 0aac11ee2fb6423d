"""Reading a labels run (the format is in the labels_format contract and DESIGN.md):

    <session>/labels/<run>/run.json
    <session>/labels/<run>/<pass>/view-XX/{mask.png, confidence.png, label.json}

label.json is written last, so a frame is labeled when its label.json exists; a frame
without one is *unlabeled* (the run was interrupted, or the frame is still queued).

    run = open_run(session)                # the newest run, or open_run(session, "name")
    for lf in run.frames(accepted=True, min_quality=0.8):
        lf.mask(), lf.confidence(), lf.quality, lf.objects, lf.read_frame()
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from datasets.atomic import sha256_bytes
from datasets.errors import SessionError
from datasets.png import decode_png
from datasets.session import Capture, Session, view_dir
from robot_io.types import RGBDFrame

LABEL_JSON = "label.json"
RUN_JSON = "run.json"
VALID_DEPTH = "valid_depth"  # label.json's key of valid_depth_record


def valid_depth_record(mask_png: bytes, mask: np.ndarray, depth: np.ndarray) -> dict[str, Any]:
    """label.json's "valid_depth": {"mask_sha256", "pixels": {value: n}}, the pixels of each
    mask value that have a depth return (depth > 0; values with none are left out), for the
    mask.png whose sha256 it names. An export that counts them (BOP's px_count_valid) reads
    them here instead of decoding the depth image (3-4 ms a frame); a mask.png rewritten
    without a new record no longer matches the sha256, and the export decodes the depth."""
    mask = np.ascontiguousarray(mask, np.uint8)
    x, y, w, h = cv2.boundingRect(mask)  # the objects' box: a histogram of it, not the image
    pixels: dict[str, int] = {}
    if w and h:
        box = np.s_[y : y + h, x : x + w]
        valid = cv2.compare(np.ascontiguousarray(depth[box]), 0, cv2.CMP_GT)
        hist = cv2.calcHist([np.ascontiguousarray(mask[box])], [0], valid, [256], [0, 256])
        pixels = {str(v): int(n) for v, n in enumerate(hist.ravel()) if v and n}
    return {"mask_sha256": sha256_bytes(mask_png), "pixels": pixels}


def valid_depth_counts(label: dict[str, Any], mask_png: bytes) -> np.ndarray | None:
    """(256,) int64: label.json's valid-depth pixels per mask value, when its record vouches
    for exactly these mask.png bytes; None when there is no record or it is stale."""
    rec = label.get(VALID_DEPTH)
    if not isinstance(rec, dict) or rec.get("mask_sha256") != sha256_bytes(mask_png):
        return None
    out = np.zeros(256, np.int64)
    for value, n in rec.get("pixels", {}).items():
        out[int(value)] = int(n)
    return out


@dataclass
class LabeledFrame:
    """One labeled capture of a run: its label.json and lazy access to mask and confidence."""

    session: Session
    run: str
    capture: Capture
    label: dict[str, Any]
    dir: Path  # labels/<run>/<pass>/view-XX

    @property
    def key(self) -> tuple[str, int]:
        return self.capture.key

    @property
    def pass_name(self) -> str:
        return self.capture.pass_name

    @property
    def view(self) -> int:
        return self.capture.view

    @property
    def accepted(self) -> bool:
        return bool(self.label.get("accepted", False))

    @property
    def quality(self) -> float:
        q = self.label.get("quality")
        return float("nan") if q is None else float(q)

    @property
    def reason(self) -> str | None:
        return self.label.get("reason")

    @property
    def objects(self) -> list[dict[str, Any]]:
        """[{"value": k, "name": ..., "pixels": n}, ...]: mask value k is that object."""
        return list(self.label.get("objects", []))

    @property
    def mask_path(self) -> Path:
        return self.dir / "mask.png"

    @property
    def confidence_path(self) -> Path:
        return self.dir / "confidence.png"

    @property
    def has_mask(self) -> bool:
        return self.mask_path.is_file()

    def mask_bytes(self) -> bytes:
        return _read(self.mask_path, "mask")

    def confidence_bytes(self) -> bytes:
        return _read(self.confidence_path, "confidence")

    def mask(self) -> np.ndarray:
        """(H, W) uint8: 0 = background, k = k-th object of the round."""
        return self.decode_mask(self.mask_bytes())

    def decode_mask(self, data: bytes) -> np.ndarray:
        """mask() of mask.png bytes already read (mask_bytes())."""
        return self._decode(self.mask_path, data)

    def confidence(self) -> np.ndarray | None:
        """(H, W) uint8 0..255, or None when the labeler wrote no confidence map."""
        if not self.confidence_path.is_file():
            return None
        return self._decode(self.confidence_path, self.confidence_bytes())

    def _decode(self, path: Path, data: bytes) -> np.ndarray:
        img = decode_png(data, path, "mask")
        K = self.session.intrinsics
        if img.shape != (K.height, K.width):
            raise SessionError(
                f"{path}: expected {K.width}x{K.height} as in session.json, got {img.shape[1]}x{img.shape[0]}"
            )
        return img

    def read_frame(self, verify: bool = True) -> RGBDFrame:
        return self.session.read_frame(self.capture, verify=verify)


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise SessionError(
            f"{path}: {what} file is missing (label.json says the frame is labeled)"
        ) from None


class LabelsRun:
    """One labels/<run> folder of a session."""

    def __init__(self, session: Session, name: str):
        self.session = session
        self.name = name
        self.path = session.labels_root() / name
        if not self.path.is_dir():
            known = ", ".join(session.label_runs()) or "none"
            raise SessionError(f"{session.path}: no labels run {name!r} (runs: {known})")
        self._info: dict[str, Any] | None = None

    @property
    def info(self) -> dict[str, Any]:
        """run.json ({} when the run has none yet)."""
        if self._info is None:
            p = self.path / RUN_JSON
            self._info = _load_json(p) if p.is_file() else {}
        return self._info

    def label_dir(self, capture: Capture) -> Path:
        return self.path / capture.pass_name / view_dir(capture.view)

    def load(self, capture: Capture) -> LabeledFrame | None:
        """The labeled frame of a capture, or None when it has no label.json yet."""
        d = self.label_dir(capture)
        p = d / LABEL_JSON
        if not p.is_file():
            return None
        label = _load_json(p)
        if not isinstance(label, dict) or "accepted" not in label:
            raise SessionError(
                f"{p}: expected a label record with 'accepted', got {str(label)[:80]!r}"
            )
        return LabeledFrame(self.session, self.name, capture, label, d)

    def frames(
        self,
        pass_name: str | None = None,
        accepted: bool | None = None,
        min_quality: float | None = None,
    ) -> Iterator[LabeledFrame]:
        """Labeled object frames in journal order; filter by pass, by accepted/rejected and by
        quality (a frame with no quality fails any min_quality). Unlabeled frames are left out
        (see `unlabeled()`)."""
        for c in self.session.object_captures():
            if pass_name is not None and c.pass_name != pass_name:
                continue
            lf = self.load(c)
            if lf is None:
                continue
            if accepted is not None and lf.accepted != accepted:
                continue
            if min_quality is not None and not (lf.quality >= min_quality):
                continue
            yield lf

    def unlabeled(self) -> list[Capture]:
        """Object captures of the session with no label.json in this run."""
        return [
            c
            for c in self.session.object_captures()
            if not (self.label_dir(c) / LABEL_JSON).is_file()
        ]

    def summary(self) -> dict[str, Any]:
        """Frames, accepted, rejected, unlabeled and mean quality (of accepted frames)."""
        n = acc = 0
        q: list[float] = []
        for lf in self.frames():
            n += 1
            if lf.accepted:
                acc += 1
                if lf.quality == lf.quality:
                    q.append(lf.quality)
        return {
            "run": self.name,
            "frames": n,
            "accepted": acc,
            "rejected": n - acc,
            "unlabeled": len(self.unlabeled()),
            "mean_quality": float(np.mean(q)) if q else None,
        }


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SessionError(f"{path}: not valid JSON ({e})") from None


def _created(session: Session, name: str) -> tuple[str, float, str]:
    run_dir = session.labels_root() / name
    p = run_dir / RUN_JSON
    created = ""
    if p.is_file():
        try:
            created = str(json.loads(p.read_bytes()).get("created", ""))
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            created = ""
    return (created, run_dir.stat().st_mtime, name)


def latest_run(session: Session) -> str:
    """Name of the newest labels run (by run.json "created", then folder time, then name)."""
    runs = session.label_runs()
    if not runs:
        raise SessionError(
            f"no labels run in {session.path}; run `robolabel label {session.path}` first"
        )
    return max(runs, key=lambda r: _created(session, r))


def open_run(session: Session | Path, run: str | None = None) -> LabelsRun:
    """A labels run of a session (a Session or its path); None = the newest run."""
    if not isinstance(session, Session):
        session = Session.open(Path(session))
    return LabelsRun(session, run if run is not None else latest_run(session))
