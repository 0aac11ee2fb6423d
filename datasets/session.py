"""The session archive: a folder a person can read with an image viewer.

    session.json     schema, workcell, camera (K, depth_scale, settings), T_tool_camera,
                     grid, objects, the collect config
    journal.jsonl    append-only, one line per finished capture (with its capture checks),
                     plus event lines; the journal is the truth
    background/view-00/{color,depth}.png          the background pass
    background-002/view-00/{color,depth}.png      a background re-capture (drift check)
    rounds/round-000/round.json   rounds/round-000/view-00/{color,depth}.png
    labels/<run>/...              written by the labeler, one folder per run
    gt/round-000/view-00/mask.png simulator sessions only (gt/faults.jsonl: injected faults;
                                  full-KK.png: object K's whole silhouette, clutter sessions)

A capture exists when its journal line exists. Files are written atomically before their
journal line, so a crash leaves at worst an orphan file that the resumed session rewrites.

Background passes: `background` is the first, taken before any object round;
`background-NNN` re-captures some views after NNN object rounds (before round NNN), to
check that the workcell did not move (collector/drift.py journals a "drift" event for it).

Event lines carry "event" instead of "pass"/"files": "skip" (a view the operator skipped,
with the reason; it counts as done), "drift" (a background re-capture compared with the
first pass, and the rounds it marks), "fault" (a camera reconnect, a protective stop, a
disk-full stop, ... and what was done about it).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datasets.atomic import append_durable, atomic_write_json, sha256_bytes
from datasets.errors import SessionError
from datasets.png import decode_png, depth_to_png16, png16_to_depth, read_png, write_png
from robot_io.types import Intrinsics, RGBDFrame

SCHEMA = "robolabel.session/1"
BACKGROUND = "background"
DEFAULT_DEPTH_SCALE = 0.0001  # meters per unit: 0.1 mm steps, 6.5 m range


def round_pass(index: int) -> str:
    """Pass name of object round `index`, e.g. "round-000"."""
    return f"round-{index:03d}"


def background_pass(rounds_done: int) -> str:
    """Pass name of the background pass taken after `rounds_done` object rounds:
    "background" for 0 (the first pass), else e.g. "background-002"."""
    return BACKGROUND if rounds_done == 0 else f"{BACKGROUND}-{rounds_done:03d}"


def is_background_pass(pass_name: str) -> bool:
    return pass_name == BACKGROUND or (
        pass_name.startswith(BACKGROUND + "-") and pass_name[len(BACKGROUND) + 1 :].isdigit()
    )


def background_position(pass_name: str) -> int:
    """How many object rounds came before a background pass (0 for the first pass)."""
    if not is_background_pass(pass_name):
        raise SessionError(f"expected a background pass name, got {pass_name!r}")
    return 0 if pass_name == BACKGROUND else int(pass_name[len(BACKGROUND) + 1 :])


def round_index(pass_name: str) -> int:
    if not pass_name.startswith("round-"):
        raise SessionError(f"expected a pass named round-NNN, got {pass_name!r}")
    return int(pass_name[6:])


def view_dir(view: int) -> str:
    return f"view-{view:02d}"


def capture_dir(pass_name: str, view: int) -> str:
    """Relative folder of a capture: background/view-00, background-002/view-00 or
    rounds/round-000/view-00."""
    if is_background_pass(pass_name):
        return f"{pass_name}/{view_dir(view)}"
    return f"rounds/{pass_name}/{view_dir(view)}"


@dataclass
class Capture:
    """One journal line: a finished capture of (pass, view)."""

    pass_name: str
    view: int
    files: dict[str, str]
    sha256: dict[str, str]
    T_world_tool: np.ndarray | None
    T_world_camera: np.ndarray
    time: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> tuple[str, int]:
        return (self.pass_name, self.view)

    @property
    def is_background(self) -> bool:
        """Whether this is a capture of a background pass (the first or a re-capture)."""
        return is_background_pass(self.pass_name)

    def to_json(self) -> dict[str, Any]:
        d = {
            "pass": self.pass_name,
            "view": self.view,
            "files": self.files,
            "sha256": self.sha256,
            "T_world_tool": None if self.T_world_tool is None else self.T_world_tool.tolist(),
            "T_world_camera": self.T_world_camera.tolist(),
            "time": self.time,
        }
        d.update(self.extra)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Capture:
        known = {"pass", "view", "files", "sha256", "T_world_tool", "T_world_camera", "time"}
        T_tool = d.get("T_world_tool")
        T_cam = np.array(d["T_world_camera"], dtype=np.float64)
        if T_cam.shape != (4, 4):
            raise ValueError(f"T_world_camera has shape {T_cam.shape}, expected (4, 4)")
        return cls(
            pass_name=str(d["pass"]),
            view=int(d["view"]),
            files=dict(d["files"]),
            sha256=dict(d.get("sha256", {})),
            T_world_tool=None if T_tool is None else np.array(T_tool, dtype=np.float64),
            T_world_camera=T_cam,
            time=float(d.get("time", 0.0)),
            extra={k: v for k, v in d.items() if k not in known},
        )


class Session:
    """Read and write one session archive. Use Session.create() or Session.open()."""

    def __init__(
        self,
        path: Path,
        meta: dict[str, Any],
        captures: dict[tuple[str, int], Capture],
        events: list[dict[str, Any]] | None = None,
    ):
        self.path = Path(path)
        self.meta = meta
        self._captures = captures
        self.events = events or []  # journal lines that are not captures, in order
        self._clutter: tuple[tuple[str, ...], bool] | None = None  # has_clutter_rounds

    # ---- opening -------------------------------------------------------------------------

    @classmethod
    def create(cls, path: Path, meta: dict[str, Any]) -> Session:
        """Start a new session folder; refuses a folder that already holds files."""
        path = Path(path)
        if path.exists() and any(path.iterdir()):
            raise SessionError(
                f"{path} already exists and is not empty; choose a new --out or use --resume"
            )
        for key in ("workcell", "camera", "T_tool_camera", "grid"):
            if key not in meta:
                raise SessionError(f"session metadata needs {key!r}")
        meta = {"schema": SCHEMA, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **meta}
        meta["camera"].setdefault("depth_scale", DEFAULT_DEPTH_SCALE)
        path.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path / "session.json", meta)
        (path / "journal.jsonl").touch()
        return cls(path, meta, {})

    @classmethod
    def open(cls, path: Path, repair: bool = False) -> Session:
        """Open an existing session and replay its journal; `repair` (for resuming a
        collection) cuts off a torn last journal line so appends start clean."""
        path = Path(path)
        meta_path = path / "session.json"
        if not meta_path.is_file():
            raise SessionError(f"{path} is not a session: no session.json in it")
        try:
            meta = json.loads(meta_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise SessionError(f"{meta_path}: not valid JSON ({e})") from None
        if not isinstance(meta, dict) or not str(meta.get("schema", "")).startswith(
            "robolabel.session/"
        ):
            raise SessionError(
                f"{meta_path}: expected schema {SCHEMA!r}, got {meta.get('schema')!r}"
            )
        events: list[dict[str, Any]] = []
        captures = _replay_journal(path / "journal.jsonl", repair, events)
        return cls(path, meta, captures, events)

    @staticmethod
    def is_session(path: Path) -> bool:
        return (Path(path) / "session.json").is_file()

    # ---- metadata ------------------------------------------------------------------------

    @property
    def intrinsics(self) -> Intrinsics:
        cam = self.meta["camera"]
        return Intrinsics.from_K(cam["K"], int(cam["width"]), int(cam["height"]), cam.get("dist"))

    @property
    def depth_scale(self) -> float:
        return float(self.meta["camera"].get("depth_scale", DEFAULT_DEPTH_SCALE))

    @property
    def view_ids(self) -> list[int]:
        return [int(v["id"]) for v in self.meta["grid"]["viewpoints"]]

    @property
    def simulated(self) -> bool:
        return bool(self.meta.get("simulated", False))

    @property
    def workcell_pose(self) -> np.ndarray | None:
        """(4, 4) T_world_workcell, or None when the session does not know where its workcell
        is (imported frames without a workcell pose)."""
        T = self.meta.get("workcell", {}).get("T_world_workcell")
        if T is None:
            return None
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            raise SessionError(f"{self.path}/session.json: workcell T_world_workcell is not 4x4")
        return T

    @property
    def camera_poses_known(self) -> bool:
        """False when the captures' T_world_camera are placeholders (identity), as for
        imported frames without poses: then every view is its own world."""
        if "camera_poses" in self.meta:
            return bool(self.meta["camera_poses"])
        return bool(self.meta.get("source", {}).get("poses_known", True))

    @property
    def T_tool_camera(self) -> np.ndarray:
        return np.array(self.meta["T_tool_camera"], dtype=np.float64)

    # ---- captures ------------------------------------------------------------------------

    def captures(self, pass_name: str | None = None) -> list[Capture]:
        """Journaled captures in journal order, optionally of one pass."""
        return [c for c in self._captures.values() if pass_name in (None, c.pass_name)]

    def has(self, pass_name: str, view: int) -> bool:
        return (pass_name, view) in self._captures

    def get(self, pass_name: str, view: int) -> Capture:
        try:
            return self._captures[(pass_name, view)]
        except KeyError:
            raise SessionError(
                f"{self.path}: no capture of {pass_name} {view_dir(view)} in journal.jsonl"
            ) from None

    def background(self, view: int) -> Capture:
        return self.get(BACKGROUND, view)

    def object_captures(self) -> list[Capture]:
        """All captures of object rounds, in journal order."""
        return [c for c in self._captures.values() if not c.is_background]

    def round_passes(self) -> list[str]:
        return sorted({c.pass_name for c in self.object_captures()})

    def background_passes(self) -> list[str]:
        """Background passes with captures, in the order they were taken."""
        names = {c.pass_name for c in self._captures.values() if c.is_background}
        return sorted(names, key=background_position)

    def drift_marked_rounds(self) -> dict[str, str]:
        """Round pass -> the background re-capture whose drift check marked it (the workcell
        had moved beyond the bound by then)."""
        marked: dict[str, str] = {}
        for e in self.events_of("drift"):
            for r in e.get("marked_rounds", []):
                marked.setdefault(r, e["pass"])
        return marked

    def background_for(self, round_name: str, view: int) -> Capture | None:
        """The background capture to label `view` of `round_name` against: the nearest
        background pass that saw the workcell where the round saw it, and has this view.

        A round marked by a drift check (the workcell had moved by the time of a background
        re-capture taken after it) uses the first background pass after it; any other round
        the last one before it (the first pass unless a re-capture came between). A pass
        not named round-NNN gets the first pass. None when no background pass has the view."""
        have = [p for p in self.background_passes() if self.has(p, view)]
        if not have:
            return None
        if not (round_name.startswith("round-") and round_name[6:].isdigit()):
            return self.get(have[0], view)
        position = round_index(round_name)  # round r sits between passes r and r + 1
        before = [p for p in have if background_position(p) <= position]
        after = [p for p in have if background_position(p) > position]
        if round_name in self.drift_marked_rounds() and after:
            return self.get(after[0], view)
        return self.get((before or after)[-1 if before else 0], view)

    # ---- events --------------------------------------------------------------------------

    def events_of(self, kind: str | None = None) -> list[dict[str, Any]]:
        """Journaled event lines of one kind (skip, drift, fault, workcell_pose, ...), or all,
        in journal order (`self.events` is the list of all)."""
        return [e for e in self.events if kind in (None, e.get("event"))]

    def append_event(self, kind: str, **fields: Any) -> dict[str, Any]:
        """Journal one event line {"event": kind, "time": ..., **fields}."""
        event = {"event": kind, "time": time.time(), **fields}
        line = (json.dumps(event, separators=(",", ":")) + "\n").encode()
        append_durable(self.path / "journal.jsonl", line)
        self.events.append(event)
        return event

    def skipped(self, pass_name: str, view: int) -> bool:
        """Whether the operator skipped this view of this pass (a journaled "skip")."""
        return any(
            e.get("pass") == pass_name and e.get("view") == view for e in self.events_of("skip")
        )

    def write_capture(
        self,
        pass_name: str,
        view: int,
        frame: RGBDFrame,
        T_world_tool: np.ndarray | None,
        extra: dict[str, Any] | None = None,
        before_journal: Callable[[], None] | None = None,
    ) -> Capture:
        """Write color, depth (and simulator ground truth), then append the journal line.

        extra: more JSON-able fields for the line (the collector's capture checks).
        before_journal: called with no argument after the files, before the line (the
        simulator's fault injection kills the process there)."""
        if self.has(pass_name, view):
            raise SessionError(f"{self.path}: {pass_name} {view_dir(view)} is already captured")
        if frame.T_world_camera is None:
            raise SessionError("a capture needs T_world_camera; compose it from the arm pose")
        extra = dict(extra or {})
        rel = capture_dir(pass_name, view)
        files = {"color": f"{rel}/color.png", "depth": f"{rel}/depth.png"}
        sha = {
            "color": write_png(self.path / files["color"], frame.color),
            "depth": write_png(
                self.path / files["depth"], depth_to_png16(frame.depth, self.depth_scale)
            ),
        }
        if frame.ground_truth is not None and "mask" in frame.ground_truth:
            gt_rel = f"gt/{pass_name}/{view_dir(view)}/mask.png"
            files["gt_mask"] = gt_rel
            sha["gt_mask"] = write_png(self.path / gt_rel, frame.ground_truth["mask"])
        for k, full in enumerate((frame.ground_truth or {}).get("full", []), start=1):
            key = f"gt_full_{k:02d}"  # object k's whole silhouette (clutter sessions)
            files[key] = f"gt/{pass_name}/{view_dir(view)}/full-{k:02d}.png"
            sha[key] = write_png(self.path / files[key], np.asarray(full, np.uint8) * 255)
        capture = Capture(
            pass_name=pass_name,
            view=view,
            files=files,
            sha256=sha,
            T_world_tool=None if T_world_tool is None else np.asarray(T_world_tool, np.float64),
            T_world_camera=np.asarray(frame.T_world_camera, np.float64),
            time=time.time(),
            extra={"timestamp": frame.timestamp, **extra},
        )
        if before_journal is not None:
            before_journal()
        self._append_journal(capture)
        self._captures[capture.key] = capture
        return capture

    def _append_journal(self, capture: Capture) -> None:
        line = (json.dumps(capture.to_json(), separators=(",", ":")) + "\n").encode()
        append_durable(self.path / "journal.jsonl", line)

    def write_round(
        self,
        pass_name: str,
        objects: list[dict[str, Any]],
        note: str = "",
        clutter: dict[str, Any] | None = None,
    ) -> None:
        """rounds/round-NNN/round.json: which objects were placed (and, in sim, where).
        clutter: for a clutter round, {"new": the object added, "background": the pass it
        was added to (the previous round, or "background" for the first)}; `objects` then
        lists everything in the workcell, k-th = mask value k."""
        self._clutter = None
        record = {"round": pass_name, "objects": objects, "note": note}
        if clutter is not None:
            record["clutter"] = clutter
        atomic_write_json(self.path / "rounds" / pass_name / "round.json", record)

    def clutter_round(self, pass_name: str) -> dict[str, Any] | None:
        """round.json's clutter record ({"new", "background"}) of a clutter round, else None."""
        try:
            info = self.round_info(pass_name)
        except (SessionError, ValueError):
            return None
        c = info.get("clutter")
        return c if isinstance(c, dict) else None

    def has_clutter_rounds(self) -> bool:
        """Whether any object round was collected with --clutter (its round.json says so).
        Read once per set of rounds (write_round forgets it): the labeler asks for every
        frame, and reading every round.json took 0.4 ms a time on a 5-round session."""
        passes = tuple(self.round_passes())
        if self._clutter is None or self._clutter[0] != passes:
            self._clutter = (passes, any(self.clutter_round(p) is not None for p in passes))
        return self._clutter[1]

    def round_info(self, pass_name: str) -> dict[str, Any]:
        p = self.path / "rounds" / pass_name / "round.json"
        if not p.is_file():
            raise SessionError(f"{p}: round record is missing")
        return json.loads(p.read_text())

    @property
    def version(self) -> int:
        """Increases by one with every change of session.json after the collection (e.g. a
        registered workcell pose); 1 for a session as collected."""
        return int(self.meta.get("version", 1))

    def set_workcell_pose(self, T_world_workcell: np.ndarray, record: dict[str, Any]) -> None:
        """A new session version with another workcell pose: the old pose goes to the
        journal first (an "event" line with `record`), then session.json is replaced."""
        T = np.asarray(T_world_workcell, np.float64)
        if T.shape != (4, 4):
            raise SessionError(f"expected a (4, 4) T_world_workcell, got {T.shape}")
        version = self.version + 1
        event = {
            "event": "workcell_pose",
            "version": version,
            "time": time.time(),
            "old": self.meta["workcell"].get("T_world_workcell"),
            "old_record": self.meta.get("calibration", {}).get("workcell_pose"),
            "new": T.tolist(),
            **record,
        }
        line = (json.dumps(event, separators=(",", ":")) + "\n").encode()
        append_durable(self.path / "journal.jsonl", line)
        self.events.append(event)
        meta = json.loads(json.dumps(self.meta))  # a copy: self.meta changes only once written
        meta["workcell"] = {**meta["workcell"], "T_world_workcell": T.tolist()}
        meta["version"] = version
        meta.setdefault("calibration", {})["workcell_pose"] = {"version": version, **record}
        atomic_write_json(self.path / "session.json", meta)
        self.meta = meta

    # ---- reading frames ------------------------------------------------------------------

    def read_bytes(self, capture: Capture, key: str, verify: bool = True) -> bytes:
        path = self.path / capture.files[key]
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise SessionError(f"{path}: file is missing (journaled in journal.jsonl)") from None
        want = capture.sha256.get(key)
        if verify and want and sha256_bytes(data) != want:
            raise SessionError(
                f"{path}: sha256 differs from journal.jsonl (file changed or corrupt)"
            )
        return data

    def read_frame(self, capture: Capture, verify: bool = True) -> RGBDFrame:
        """Decode one capture into an RGBDFrame (depth in meters, T_world_camera set)."""
        color = decode_png(
            self.read_bytes(capture, "color", verify), self.path / capture.files["color"], "color"
        )
        K = self.intrinsics
        if color.shape[:2] != (K.height, K.width):
            raise SessionError(
                f"{self.path / capture.files['color']}: expected {K.width}x{K.height} as in "
                f"session.json, got {color.shape[1]}x{color.shape[0]}"
            )
        return RGBDFrame(
            color=color,
            depth=self.read_depth(capture, verify),
            intrinsics=K,
            T_world_camera=capture.T_world_camera,
            timestamp=float(capture.extra.get("timestamp", capture.time)),
            device={
                "model": self.meta["camera"].get("model", ""),
                "serial": self.meta["camera"].get("serial", ""),
            },
        )

    def read_depth(self, capture: Capture, verify: bool = True) -> np.ndarray:
        """The capture's depth image in meters (float32, 0 = no return), alone: its colour
        left undecoded (a colour PNG takes ~2x a depth PNG to decode)."""
        units = decode_png(
            self.read_bytes(capture, "depth", verify), self.path / capture.files["depth"], "depth"
        )
        K = self.intrinsics
        if units.shape != (K.height, K.width):
            raise SessionError(
                f"{self.path / capture.files['depth']}: expected {K.width}x{K.height} as in "
                f"session.json, got {units.shape[1]}x{units.shape[0]}"
            )
        return png16_to_depth(units, self.depth_scale)

    def read_gt_mask(self, capture: Capture) -> np.ndarray | None:
        """Simulator ground-truth mask, or None when the session has none for this capture."""
        if "gt_mask" not in capture.files:
            return None
        return read_png(self.path / capture.files["gt_mask"], "mask")

    def read_gt_full(self, capture: Capture) -> dict[int, np.ndarray]:
        """Simulator full silhouettes {mask value k: (H, W) bool} of a clutter capture (each
        object as if alone in the scene); {} when the capture has none."""
        keys = sorted(k for k in capture.files if k.startswith("gt_full_"))
        return {int(k[8:]): read_png(self.path / capture.files[k], "mask") > 0 for k in keys}

    # ---- labels runs ---------------------------------------------------------------------

    def labels_root(self) -> Path:
        return self.path / "labels"

    def label_runs(self) -> list[str]:
        root = self.labels_root()
        return sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []

    def label_dir(self, run: str, capture: Capture) -> Path:
        return self.labels_root() / run / capture.pass_name / view_dir(capture.view)


def _replay_journal(
    path: Path, repair: bool, events: list[dict[str, Any]] | None = None
) -> dict[tuple[str, int], Capture]:
    """Replay journal.jsonl. A torn last line (a crash mid-append) is cut off; any other
    unreadable line is an error naming it. Event lines (with an "event" key) go to `events`."""
    if not path.is_file():
        raise SessionError(f"{path}: journal is missing")
    data = path.read_bytes()
    captures: dict[tuple[str, int], Capture] = {}
    lines = data.split(b"\n")
    torn_tail = lines[-1]  # b"" when the file ends with a newline
    for number, raw in enumerate(lines[:-1], start=1):
        if not raw.strip():
            continue
        try:
            record = json.loads(raw)
            if isinstance(record, dict) and "event" in record:
                if events is not None:
                    events.append(record)
                continue
            capture = Capture.from_json(record)
        except (ValueError, KeyError, TypeError) as e:
            raise SessionError(f"{path} line {number}: not a valid capture record ({e})") from None
        if capture.key in captures:
            raise SessionError(
                f"{path} line {number}: {capture.pass_name} {view_dir(capture.view)} is journaled twice"
            )
        captures[capture.key] = capture
    if torn_tail and repair:
        # Written without its newline: the process died mid-append. Drop it so the next
        # append starts on a clean line; the capture is redone on resume.
        with open(path, "r+b") as f:
            f.truncate(len(data) - len(torn_tail))
    return captures


def iter_sessions(paths: list[Path]) -> Iterator[Path]:
    """Each path that is a session, or each session folder directly inside a path."""
    for p in map(Path, paths):
        if Session.is_session(p):
            yield p
        elif p.is_dir():
            found = sorted(c for c in p.iterdir() if Session.is_session(c))
            if not found:
                raise SessionError(f"{p} is neither a session nor a folder of sessions")
            yield from found
        else:
            raise SessionError(f"{p}: no such session or folder")
