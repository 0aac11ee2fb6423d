"""What every exporter shares: options, the plan (which rounds go to which split), samples
read lazily from the session, the streaming driver, and shard atomicity.

Streaming: the driver walks one split at a time, one round at a time, one frame at a time;
a writer holds at most one open shard (its per-shard metadata), never the whole export. A
shard is written under a temporary name (`.NAME.tmp-PID`) and renamed when complete and
durable (publish; BOP's scenes, one per round, in groups of --shard-size frames:
PendingShards), so a crash, a power loss or an error leaves complete shards or none; the
renames are synced once, then index.json is written last. While the export runs, a thread
writes its dirty pages to disk (datasets.atomic.write_ahead), so a shard's closing sync
waits for its last writes, not for the whole shard.

Split by round: a round is one placement of the objects, so all frames of a round go to the
same split (no placement is seen in both train and val). Rounds are ordered by the sha256 of
"session/round" (deterministic, independent of the order sessions are given) and the first
round(fraction * n) go to the first split, and so on (largest remainders get the leftovers).

Labels: "auto" (the labels run's masks and confidence) or "gt" (simulator sessions: the same
frames, selected by the labels run's acceptance and --min-quality, but with the simulator's
exact masks from gt/, value k = k-th object of round.json, and full confidence), so that a
network can be trained on both and the labels' cost measured (`robolabel bench train`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import shutil
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from datasets.atomic import atomic_write_json, make_durable, write_ahead
from datasets.errors import SessionError
from datasets.labels import LabeledFrame, open_run, valid_depth_counts
from datasets.malloc import reuse_freed_buffers
from datasets.png import PNG_SIGNATURE, decode_png
from datasets.session import Session, iter_sessions, view_dir

INDEX = "index.json"
INDEX_SCHEMA = "robolabel.export/1"
DEFAULT_SHARD_SIZE = 1000
LABEL_SOURCES = ("auto", "gt")  # the labels run's masks, or the simulator's exact masks
_PNG_IEND = b"IEND\xaeB`\x82"


def parse_split(text: str | None) -> dict[str, float]:
    """ "train=0.9,val=0.1" -> {"train": 0.9, "val": 0.1}; fractions must sum to 1."""
    if not text:
        return {"train": 1.0}
    out: dict[str, float] = {}
    for part in text.split(","):
        name, sep, value = part.strip().partition("=")
        name = name.strip()
        try:
            frac = float(value)
        except ValueError:
            frac = float("nan")
        if not sep or not re.fullmatch(r"[A-Za-z0-9_-]+", name) or not (0.0 <= frac <= 1.0):
            raise SessionError(
                f"--split: expected NAME=FRACTION[,NAME=FRACTION...] like train=0.9,val=0.1, got {part!r}"
            )
        if name in out:
            raise SessionError(f"--split: split {name!r} is given twice")
        out[name] = frac
    total = sum(out.values())
    if abs(total - 1.0) > 1e-6:
        raise SessionError(f"--split: fractions must sum to 1, got {total:g} in {text!r}")
    return out


@dataclass
class ExportOptions:
    run: str | None = None  # labels run; None = the newest run of each session
    min_quality: float | None = None  # accepted frames below this quality are left out
    split: dict[str, float] = field(default_factory=lambda: {"train": 1.0})
    shard_size: int = DEFAULT_SHARD_SIZE  # frames per shard
    skip_bad: bool = False  # go on past unreadable frames / sessions, and list them
    verify: bool = True  # check capture files against their journal sha256
    format_options: dict[str, Any] = field(default_factory=dict)  # e.g. hdf5 rgb_compression
    labels: str = "auto"  # "gt": the same frames with the simulator's exact masks

    def __post_init__(self) -> None:
        if self.labels not in LABEL_SOURCES:
            raise SessionError(
                f"--labels must be one of {', '.join(LABEL_SOURCES)}, got {self.labels!r}"
            )
        if self.shard_size < 1:
            raise SessionError(f"--shard-size must be >= 1, got {self.shard_size}")
        if self.min_quality is not None and not (0.0 <= self.min_quality <= 1.0):
            raise SessionError(f"--min-quality must be in [0, 1], got {self.min_quality}")

    def to_json(self) -> dict[str, Any]:
        return {
            "run": self.run,
            "min_quality": self.min_quality,
            "split": self.split,
            "shard_size": self.shard_size,
            "skip_bad": self.skip_bad,
            "format_options": self.format_options,
            "labels": self.labels,
        }


class Progress(Protocol):
    def start(self, total: int) -> None: ...

    def advance(self, n: int = 1) -> None: ...

    def stop(self) -> None: ...


class NoProgress:
    def start(self, total: int) -> None:
        pass

    def advance(self, n: int = 1) -> None:
        pass

    def stop(self) -> None:
        pass


class ObjectTable:
    """Export-wide object ids: 1..M by name (sorted at plan time; names first seen later
    are appended). 0 is the background."""

    def __init__(self, names: list[str]):
        self.ids: dict[str, int] = {n: i + 1 for i, n in enumerate(sorted(set(names)))}

    def id(self, name: str) -> int:
        if name not in self.ids:
            self.ids[name] = len(self.ids) + 1
        return self.ids[name]

    def names(self) -> list[str]:
        """Names indexed by id: names()[0] = "background"."""
        out = ["background"] + [""] * len(self.ids)
        for n, i in self.ids.items():
            out[i] = n
        return out

    def to_json(self) -> dict[str, str]:
        return {str(i): n for n, i in sorted(self.ids.items(), key=lambda kv: kv[1])}


@dataclass
class Unit:
    """One round of one session (one placement): the unit of the split."""

    session_path: Path
    session_name: str
    run: str
    pass_name: str
    frames: int  # captures in the round (labeled or not)

    @property
    def id(self) -> str:
        return f"{self.session_name}/{self.pass_name}"


@dataclass
class Plan:
    splits: dict[str, list[Unit]]
    objects: ObjectTable
    sources: list[dict[str, Any]]
    skipped: list[dict[str, str]]
    total: int  # captures to look at (the progress bar's total)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "session"


def _assign(units: list[Unit], split: dict[str, float]) -> dict[str, list[Unit]]:
    order = sorted(units, key=lambda u: hashlib.sha256(u.id.encode()).hexdigest())
    n = len(order)
    exact = [f * n for f in split.values()]
    counts = [math.floor(e) for e in exact]
    rest = n - sum(counts)
    by_remainder = sorted(range(len(exact)), key=lambda i: (-(exact[i] - counts[i]), i))
    for i in by_remainder[:rest]:
        counts[i] += 1
    out: dict[str, list[Unit]] = {}
    start = 0
    for name, c in zip(split, counts, strict=True):
        out[name] = sorted(order[start : start + c], key=lambda u: (u.session_name, u.pass_name))
        start += c
    return out


def make_plan(sessions: list[Path], options: ExportOptions) -> Plan:
    """Find the sessions, their labels runs and rounds, and assign rounds to splits."""
    units: list[Unit] = []
    names: list[str] = []
    sources: list[dict[str, Any]] = []
    skipped: list[dict[str, str]] = []
    used: dict[str, int] = {}
    paths = list(iter_sessions([Path(p) for p in sessions]))
    if not paths:
        raise SessionError("no sessions to export")
    for path in paths:
        try:
            session = Session.open(path)
            run = open_run(session, options.run)
            if options.labels == "gt" and not any(
                "gt_mask" in c.files for c in session.object_captures()
            ):
                raise SessionError(
                    f"{path}: no ground-truth masks (gt/) in journal.jsonl; --labels gt is for "
                    "simulator sessions, export this one with --labels auto"
                )
        except SessionError as e:
            if not options.skip_bad:
                raise
            skipped.append({"what": str(path), "reason": str(e)})
            continue
        base = _safe(path.name)
        used[base] = used.get(base, 0) + 1
        sname = base if used[base] == 1 else f"{base}_{used[base]}"
        sources.append(
            {
                "session": str(path.resolve()),
                "name": sname,
                "run": run.name,
                "config_hash": run.info.get("config_hash"),
                "labeler_version": run.info.get("labeler_version"),
            }
        )
        for pass_name in session.round_passes():
            n = len(session.captures(pass_name))
            units.append(Unit(path, sname, run.name, pass_name, n))
            # label.json names the objects too (the table grows as needed): a bad round.json
            # is not an error here
            with contextlib.suppress(SessionError, KeyError, TypeError, json.JSONDecodeError):
                names += [o["name"] for o in session.round_info(pass_name).get("objects", [])]
    if not units and not options.skip_bad:
        raise SessionError("the sessions have no object rounds to export")
    return Plan(
        splits=_assign(units, options.split),
        objects=ObjectTable(names),
        sources=sources,
        skipped=skipped,
        total=sum(u.frames for u in units),
    )


def check_png(
    data: bytes, source: Path, width: int, height: int, bit_depth: int, color_type: int
) -> None:
    """Cheap integrity check of PNG bytes passed through without decoding: signature, IHDR
    size/bit depth/color type, and the IEND trailer (a truncated file has none)."""
    if len(data) < 45 or not data.startswith(PNG_SIGNATURE) or data[12:16] != b"IHDR":
        raise SessionError(f"{source}: not a readable PNG (truncated or corrupt)")
    w, h, depth, ctype = struct.unpack(">IIBB", data[16:26])
    if not data.endswith(_PNG_IEND):
        raise SessionError(f"{source}: not a readable PNG (truncated or corrupt)")
    if (w, h) != (width, height) or depth != bit_depth or ctype != color_type:
        raise SessionError(
            f"{source}: expected a {width}x{height} PNG of {bit_depth}-bit color type {color_type}, "
            f"got {w}x{h} {depth}-bit color type {ctype}"
        )


class Sample:
    """One accepted labeled frame, read lazily: bytes for formats that pass PNGs through,
    arrays for formats that store pixels. Every read names the file when it fails."""

    def __init__(
        self,
        lf: LabeledFrame,
        unit: Unit,
        split: str,
        objects: ObjectTable,
        verify: bool,
        labels: str = "auto",
    ):
        self.lf = lf
        self.unit = unit
        self.split = split
        self.verify = verify
        self.labels = labels
        s = lf.session
        self.session = s
        K = s.intrinsics
        self.width, self.height = K.width, K.height
        self.K = K.K
        self.dist = list(K.dist)  # k1 k2 p1 p2 k3: frames are exported as captured, not undistorted
        self.depth_scale = s.depth_scale  # meters per depth unit
        self.T_world_camera = lf.capture.T_world_camera
        self.quality = lf.quality
        self.pass_name = lf.pass_name
        self.view = lf.view
        self.key = f"{unit.session_name}__{lf.pass_name}__{view_dir(lf.view)}"
        # the mask file exported: the labels run's mask.png, or the capture's gt/ mask
        self.mask_path = lf.mask_path
        if labels == "gt":
            if "gt_mask" not in lf.capture.files:
                where = f"{s.path}/{lf.pass_name}/{view_dir(lf.view)}"
                raise SessionError(f"{where}: no ground-truth mask in journal.jsonl (--labels gt)")
            self.mask_path = s.path / lf.capture.files["gt_mask"]
        self.objects = []
        for o in sorted(self._mask_objects(), key=lambda o: int(o["value"])):
            rec = {
                "value": int(o["value"]),
                "id": objects.id(str(o["name"])),
                "name": str(o["name"]),
                "pixels": int(o.get("pixels", -1)),
            }
            if o.get("placed_pixels"):  # clutter labels: its pixels in the round it was added
                rec["placed_pixels"] = int(o["placed_pixels"])
            self.objects.append(rec)
        self._cache: dict[str, Any] = {}

    def _mask_objects(self) -> list[dict[str, Any]]:
        """The mask's values and names: label.json's objects, or with gt labels the round's
        placed objects (gt value k = k-th object of round.json; pixels not counted)."""
        if self.labels != "gt":
            return self.lf.objects
        placed = self.round_objects()
        if not placed:
            raise SessionError(
                f"{self.session.path}/rounds/{self.lf.pass_name}/round.json: no readable object "
                "list, which --labels gt needs to name the ground-truth mask values"
            )
        return [
            {"value": k, "name": str(o.get("name", f"object-{k}")), "pixels": -1}
            for k, o in enumerate(placed, start=1)
        ]

    def _path(self, key: str) -> Path:
        return self.session.path / self.lf.capture.files[key]

    def _bytes(self, key: str) -> bytes:
        """A capture file's bytes, unverified (the caller checks the PNG first, so that a
        truncated file is reported as such, then the journal's sha256); read once."""
        if ("bytes", key) not in self._cache:
            self._cache[("bytes", key)] = self.session.read_bytes(
                self.lf.capture, key, verify=False
            )
        return self._cache[("bytes", key)]

    def _verify(self, key: str, data: bytes) -> None:
        want = self.lf.capture.sha256.get(key)
        if self.verify and want and hashlib.sha256(data).hexdigest() != want:
            raise SessionError(
                f"{self._path(key)}: sha256 differs from journal.jsonl (file changed or corrupt)"
            )

    def color_png(self) -> bytes:
        data = self._bytes("color")
        check_png(data, self._path("color"), self.width, self.height, 8, 2)
        self._verify("color", data)
        return data

    def depth_png(self) -> bytes:
        """16-bit PNG in units of `depth_scale` meters, 0 = no return."""
        data = self._bytes("depth")
        check_png(data, self._path("depth"), self.width, self.height, 16, 0)
        self._verify("depth", data)
        return data

    def mask_png(self) -> bytes:
        if self.labels != "gt":
            if "mask_png" not in self._cache:
                self._cache["mask_png"] = self.lf.mask_bytes()
            return self._cache["mask_png"]
        data = self._bytes("gt_mask")
        check_png(data, self.mask_path, self.width, self.height, 8, 0)
        self._verify("gt_mask", data)
        return data

    def valid_depth_pixels(self) -> np.ndarray:
        """(256,) int64: per mask value, its pixels with a depth return. label.json's count
        when its record vouches for this mask.png (datasets.labels.valid_depth_counts: no
        depth decode), else counted on the decoded depth image."""
        if self.labels != "gt":
            counts = valid_depth_counts(self.lf.label, self.mask_png())
            if counts is not None:
                return counts
        return np.bincount(self.mask()[self.depth_units() > 0], minlength=256)

    def full_masks(self) -> dict[int, np.ndarray]:
        """{mask value: (H, W) bool full silhouette}: the simulator's amodal masks of a
        clutter capture, with gt labels only ({} otherwise: auto labels know no amodal mask)."""
        if self.labels != "gt":
            return {}
        try:
            return self.session.read_gt_full(self.lf.capture)
        except ValueError as e:
            raise SessionError(f"{self.session.path}/gt/{self.pass_name}: {e}") from None

    def confidence_png(self) -> bytes | None:
        """The labels run's confidence.png; None when it has none, and with gt labels."""
        if self.labels == "gt" or not self.lf.confidence_path.is_file():
            return None
        return self.lf.confidence_bytes()

    def color(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        data = self._bytes("color")
        img = decode_png(data, self._path("color"), "color")
        self._verify("color", data)
        return self._sized(img, "color")

    def depth_units(self) -> np.ndarray:
        """(H, W) uint16 in units of depth_scale meters."""
        data = self._bytes("depth")
        img = decode_png(data, self._path("depth"), "depth")
        self._verify("depth", data)
        return self._sized(img, "depth")

    def _sized(self, img: np.ndarray, key: str) -> np.ndarray:
        if img.shape[:2] != (self.height, self.width):
            raise SessionError(
                f"{self._path(key)}: expected {self.width}x{self.height} as in session.json, "
                f"got {img.shape[1]}x{img.shape[0]}"
            )
        return img

    def mask(self) -> np.ndarray:
        """(H, W) uint8, 0 = background, k = objects[k-1] (value k)."""
        if "mask" not in self._cache:
            if self.labels == "gt":
                mask = decode_png(self.mask_png(), self.mask_path, "mask")
                self._cache["mask"] = self._sized(mask, "gt_mask")
            else:
                self._cache["mask"] = self.lf.decode_mask(self.mask_png())
        return self._cache["mask"]

    def confidence(self) -> np.ndarray:
        """(H, W) uint8; all 255 when the labeler wrote no confidence map, and with gt labels."""
        c = None if self.labels == "gt" else self.lf.confidence()
        return np.full((self.height, self.width), 255, np.uint8) if c is None else c

    def meta(self) -> dict[str, Any]:
        """The per-sample JSON record shared by the formats."""
        label = self.lf.label
        prov = label.get("provenance", {})
        return {
            "key": self.key,
            "session": self.unit.session_name,
            "pass": self.pass_name,
            "view": self.view,
            "split": self.split,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": self.dist,
            "T_world_camera": self.T_world_camera.tolist(),
            "depth_scale": self.depth_scale,
            "quality": None if self.quality != self.quality else self.quality,
            "objects": self.objects,
            "run": self.lf.run,
            "labels": self.labels,
            "labeler_version": prov.get("labeler_version"),
            "config_hash": prov.get("config_hash"),
        }

    def round_objects(self) -> list[dict[str, Any]]:
        """round.json objects (may carry a pose "T_world_object"), [] when unreadable."""
        try:
            return list(self.session.round_info(self.pass_name).get("objects", []))
        except (SessionError, json.JSONDecodeError):
            return []


class Writer(Protocol):
    """A format's shard writer. `prepare` does every read (and may raise SessionError: the
    frame is bad); `write` only writes what `prepare` returned."""

    name: str
    shard_per_round: bool  # start a new shard at each round (BOP scenes)

    def prepare(self, sample: Sample) -> Any: ...

    def fits(self, prepared: Any) -> bool: ...

    def open_shard(self, split: str, index: int) -> None: ...

    def write(self, prepared: Any) -> None: ...

    def close_shard(self) -> dict[str, Any]: ...

    def abort_shard(self) -> None: ...

    def finish(self, index: dict[str, Any]) -> None: ...


def tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def _shard_paths(tmp: Path) -> list[Path]:
    """A temporary shard and, for a folder, every file and folder in it."""
    paths = [tmp]
    if tmp.is_dir():
        for d, _, files in os.walk(tmp):
            paths += [Path(d) / f for f in files] + [Path(d)]
    return paths


def publish(tmp: Path, final: Path) -> None:
    """Rename a finished temporary shard (file or folder) to its final name once its files
    are durable (one filesystem sync for a whole shard folder where Linux has syncfs,
    rather than an fsync per image): a shard under its final name is whole after a power
    loss. The renames themselves are made durable once, by run_export before index.json,
    not one sync per shard: a rename lost to a power loss leaves a temporary folder and no
    index."""
    make_durable(tmp.parent, _shard_paths(tmp))
    os.replace(tmp, final)


class PendingShards:
    """Finished temporary shards published together once they hold `frames` frames: one
    filesystem sync for several small shards (BOP's scenes, one per round) instead of one
    each, which waits for the disk to flush its cache every time. Call publish() at the
    end of the export, discard() when it fails."""

    def __init__(self, frames: int):
        self.frames = frames
        self._shards: list[tuple[Path, Path, int]] = []

    @property
    def finals(self) -> list[Path]:
        return [final for _, final, _ in self._shards]

    def add(self, tmp: Path, final: Path, frames: int) -> None:
        self._shards.append((tmp, final, frames))
        if sum(n for _, _, n in self._shards) >= self.frames:
            self.publish()

    def publish(self) -> None:
        if not self._shards:
            return
        paths = [p for tmp, _, _ in self._shards for p in _shard_paths(tmp)]
        make_durable(self._shards[0][0].parent, paths)
        for tmp, final, _ in self._shards:
            os.replace(tmp, final)
        self._shards = []

    def discard(self) -> None:
        for tmp, _, _ in self._shards:
            discard(tmp)
        self._shards = []


def discard(tmp: Path | None) -> None:
    if tmp is None:
        return
    if tmp.is_dir():
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        tmp.unlink(missing_ok=True)


@dataclass
class ExportResult:
    out: Path
    index: dict[str, Any]

    @property
    def frames(self) -> int:
        return sum(s["frames"] for s in self.index["splits"].values())

    @property
    def skipped(self) -> list[dict[str, str]]:
        return self.index["skipped"]


def _frames(unit: Unit, run_cache: dict[Path, Any]) -> Iterator[tuple[Any, Any]]:
    """(capture, LabeledFrame | None | SessionError) for each capture of a round."""
    run = run_cache[unit.session_path]
    for c in run.session.captures(unit.pass_name):
        try:
            yield c, run.load(c)
        except SessionError as e:
            yield c, e


def _stream_split(
    split: str,
    units: list[Unit],
    writer: Writer,
    plan: Plan,
    options: ExportOptions,
    progress: Progress,
    counts: dict[str, int],
    skipped: list[dict[str, str]],
) -> dict[str, Any]:
    """Every accepted frame of one split's rounds through the writer, shard by shard; the
    split's index record. Left-out frames are counted in `counts`, bad ones (with
    skip_bad) listed in `skipped`."""
    run_cache: dict[Path, Any] = {}
    info = {"frames": 0, "rounds": [u.id for u in units], "shards": []}
    open_ = False
    in_shard = 0
    shard_index = 0
    for unit in units:
        if unit.session_path not in run_cache:
            run_cache = {unit.session_path: open_run(Session.open(unit.session_path), unit.run)}
        if open_ and writer.shard_per_round and in_shard:
            info["shards"].append(writer.close_shard())
            open_, in_shard = False, 0
        for capture, lf in _frames(unit, run_cache):
            progress.advance()
            where = f"{unit.session_path}/{capture.pass_name}/{view_dir(capture.view)}"
            try:
                if isinstance(lf, SessionError):
                    raise lf
                if lf is None:
                    counts["unlabeled"] += 1
                    continue
                if not lf.accepted:
                    counts["rejected"] += 1
                    continue
                if options.min_quality is not None and not (lf.quality >= options.min_quality):
                    counts["below_min_quality"] += 1
                    continue
                prepared = writer.prepare(
                    Sample(lf, unit, split, plan.objects, options.verify, options.labels)
                )
            except SessionError as e:
                if not options.skip_bad:
                    raise
                skipped.append({"what": where, "reason": str(e)})
                continue
            if open_ and (in_shard >= options.shard_size or not writer.fits(prepared)):
                info["shards"].append(writer.close_shard())
                open_, in_shard = False, 0
            if not open_:
                writer.open_shard(split, shard_index)
                shard_index += 1
                open_ = True
            writer.write(prepared)
            in_shard += 1
            info["frames"] += 1
    if open_:
        info["shards"].append(writer.close_shard())
    return info


def run_export(
    sessions: list[Path],
    out: Path,
    writer_factory: Callable[[Path, ObjectTable, ExportOptions], Writer],
    options: ExportOptions,
    progress: Progress | None = None,
    fmt: str = "",
) -> ExportResult:
    """Plan, then stream every accepted frame through the format's writer into `out`.

    The process keeps the memory a frame freed for the next one (datasets.malloc): on one
    core, a BOP export's CPU per frame fell by a third with it (fresh pages faulted in,
    the heap trimmed and grown again: 13.6 % of perf's samples were page faults alone)."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise SessionError(f"{out} already exists and is not empty; choose a new --out")
    plan = make_plan(sessions, options)
    reuse_freed_buffers()
    out.mkdir(parents=True, exist_ok=True)
    writer = writer_factory(out, plan.objects, options)
    progress = progress or NoProgress()
    skipped = list(plan.skipped)
    counts = {"rejected": 0, "below_min_quality": 0, "unlabeled": 0}
    splits: dict[str, dict[str, Any]] = {}
    t0 = time.perf_counter()
    progress.start(plan.total)
    try:
        with write_ahead(out):  # the disk writes while the next frames are read
            for split, units in plan.splits.items():
                splits[split] = _stream_split(
                    split, units, writer, plan, options, progress, counts, skipped
                )
    except BaseException:
        writer.abort_shard()
        raise
    finally:
        progress.stop()
    index = {
        "schema": INDEX_SCHEMA,
        "format": fmt,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "options": options.to_json(),
        "sources": plan.sources,
        "objects": plan.objects.to_json(),
        "splits": splits,
        "filtered": counts,
        "skipped": skipped,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    writer.finish(index)
    # every shard's rename (publish) on disk before the index that lists the shards
    renamed = {(out / sh["path"]).parent for info in splits.values() for sh in info["shards"]}
    if renamed:
        make_durable(out, sorted(renamed))
    atomic_write_json(out / INDEX, index)
    return ExportResult(out, index)
