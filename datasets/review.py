"""The review report: a static HTML page a person opens with a double click to trust labels.

    build_report(session_path, out_dir, run=None) -> out_dir/index.html

    out_dir/index.html                    one page, inline CSS, no script, relative links only
    out_dir/summary.json                  the same statistics, machine readable
    out_dir/run.json                      a copy of the labels run's run.json
    out_dir/frames/<pass>/view-XX.jpg     full-size colour frame with the mask overlaid
    out_dir/frames/<pass>/view-XX.thumb.jpg   its thumbnail (what the page shows)
    out_dir/sheets/<pass>.jpg             the round's contact sheet as one image

Per round the page shows a contact sheet of the colour frames with the mask overlaid
(datasets.overlay), rejected frames framed in red with their reason, frames the run has not
labeled in grey; then per-object and per-session statistics (frames, accepted, rejected,
mean quality) and, where the session has simulator ground truth (gt/ masks), the IoU of
each object mask against it, per frame and as means. A frame whose files cannot be read is
shown with the problem instead of failing the report: a review exists to show problems.
"""

from __future__ import annotations

import html
import json
import shutil
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from datasets.atomic import atomic_write_bytes, atomic_write_json
from datasets.errors import SessionError
from datasets.labels import LabeledFrame, LabelsRun, open_run
from datasets.overlay import (
    REJECTED_RGB,
    contact_sheet,
    frame_border,
    overlay,
    palette_color,
    thumbnail,
)
from datasets.png import decode_png
from datasets.session import Capture, Session, view_dir

MARKER = ".robolabel-review"  # marks a folder as a report this module may overwrite
THUMB_WIDTH = 320
JPEG_QUALITY = 90
UNLABELED_RGB = (150, 150, 150)
PROBLEM_RGB = (255, 140, 0)

ACCEPTED, REJECTED, UNLABELED, UNREADABLE = "accepted", "rejected", "unlabeled", "unreadable"


@dataclass
class FrameReview:
    """What the report says about one object frame."""

    pass_name: str
    view: int
    status: str  # ACCEPTED | REJECTED | UNLABELED | UNREADABLE
    quality: float | None = None
    reason: str | None = None
    objects: list[str] = field(default_factory=list)  # names, index k-1 = mask value k
    pixels: dict[str, int] = field(default_factory=dict)  # mask pixels per object name
    iou: dict[str, float] = field(default_factory=dict)  # per object, where gt defines it
    has_mask: bool = False
    problems: list[str] = field(default_factory=list)
    image: str | None = None  # relative path of the full-size overlay
    thumb: str | None = None
    thumb_size: tuple[int, int] | None = None  # (width, height)

    @property
    def mean_iou(self) -> float | None:
        return _mean(self.iou.values())

    def to_json(self) -> dict[str, Any]:
        return {
            "pass": self.pass_name,
            "view": self.view,
            "status": self.status,
            "quality": self.quality,
            "reason": self.reason,
            "objects": self.objects,
            "pixels": self.pixels,
            "iou": self.iou,
            "mean_iou": self.mean_iou,
            "has_mask": self.has_mask,
            "problems": self.problems,
            "image": self.image,
            "thumb": self.thumb,
        }


def build_report(
    session_path: Path | str,
    out_dir: Path | str,
    run: str | None = None,
    thumb_width: int = THUMB_WIDTH,
) -> Path:
    """Write the review report of one labels run of a session; return out_dir/index.html.

    run: the labels run to review (a folder name under SESSION/labels/); default the newest
    one. out_dir must be new, empty, or an earlier report (it is then overwritten).
    Raises SessionError when the session has no labels run or the run does not exist.
    """
    session = Session.open(Path(session_path))
    labels = open_run(session, run)
    out = Path(out_dir)
    _prepare_out_dir(out, session)
    t0 = time.perf_counter()

    frames: list[FrameReview] = []
    rounds: dict[str, dict[str, Any]] = {}
    has_gt = any("gt_mask" in c.files for c in session.object_captures())
    for pass_name in session.round_passes():
        info = _round_info(session, pass_name)
        captures = sorted(session.captures(pass_name), key=lambda c: c.view)
        round_frames: list[FrameReview] = []
        tiles: list[np.ndarray] = []
        captions: list[str] = []
        for capture in captures:
            fr, tile = _review_frame(session, labels, capture, info["names"], out, thumb_width)
            round_frames.append(fr)
            tiles.append(tile)
            captions.append(_sheet_caption(fr))
        sheet_rel = None
        if tiles:
            sheet = contact_sheet(tiles, _sheet_cols(len(tiles)), captions)
            sheet_rel = f"sheets/{pass_name}.jpg"
            _write_jpeg(out / sheet_rel, sheet)
        rounds[pass_name] = {
            "objects": info["names"],
            "note": info["note"],
            "problems": info["problems"],
            "sheet": sheet_rel,
            **_stats(round_frames),
        }
        frames.extend(round_frames)

    summary = {
        "session": str(session.path),
        "run": labels.name,
        "run_info": _run_info(labels.info),
        "simulated": session.simulated,
        "ground_truth": has_gt,
        "background_frames": len(session.captures("background")),
        "session_stats": _stats(frames),
        "objects": _object_stats(frames),
        "rounds": {p: {k: v for k, v in r.items() if k != "problems"} for p, r in rounds.items()},
        "frames": [f.to_json() for f in frames],
        "build_seconds": round(time.perf_counter() - t0, 3),
    }
    if (labels.path / "run.json").is_file():
        atomic_write_bytes(out / "run.json", (labels.path / "run.json").read_bytes())
    atomic_write_json(out / "summary.json", summary)
    index = out / "index.html"
    page = _render(session, labels, summary, rounds, frames, (out / "run.json").is_file())
    atomic_write_bytes(index, page.encode("utf-8"))
    return index


# ---- reading one frame -----------------------------------------------------------------


def _round_info(session: Session, pass_name: str) -> dict[str, Any]:
    try:
        info = session.round_info(pass_name)
    except (SessionError, json.JSONDecodeError, UnicodeDecodeError) as e:
        return {"names": [], "note": "", "problems": [f"round.json unreadable: {e}"]}
    names = [str(o.get("name", f"object-{i + 1}")) for i, o in enumerate(info.get("objects", []))]
    return {"names": names, "note": str(info.get("note", "")), "problems": []}


def _review_frame(
    session: Session,
    labels: LabelsRun,
    capture: Capture,
    round_names: list[str],
    out: Path,
    thumb_width: int,
) -> tuple[FrameReview, np.ndarray]:
    """Review one capture; write its overlay and thumbnail; return the review and the tile."""
    fr = FrameReview(capture.pass_name, capture.view, UNLABELED, objects=list(round_names))
    color = None
    try:
        data = session.read_bytes(capture, "color")
        color = decode_png(data, session.path / capture.files["color"], "color")
    except SessionError as e:
        fr.problems.append(str(e))

    label: LabeledFrame | None = None
    mask = confidence = None
    try:
        label = labels.load(capture)
    except SessionError as e:
        fr.problems.append(str(e))
        fr.status = UNREADABLE
    if label is not None:
        fr.status = ACCEPTED if label.accepted else REJECTED
        fr.quality = None if np.isnan(label.quality) else label.quality
        fr.reason = label.reason
        if label.objects:
            fr.objects = [o["name"] for o in sorted(label.objects, key=lambda o: o["value"])]
        try:
            mask = label.mask() if label.has_mask else None
            confidence = label.confidence()
        except SessionError as e:
            fr.problems.append(str(e))
            mask = confidence = None
        if label.accepted and not label.has_mask:
            fr.problems.append(f"{label.mask_path}: accepted in label.json but no mask file")
        want = capture.sha256.get("color")
        used = ((label.label.get("provenance") or {}).get("inputs") or {}).get("color")
        if want and used and want != used:
            fr.problems.append(
                f"stale label: {capture.files['color']} changed after {labels.name} labeled it "
                "(sha256 differs from the label's provenance); relabel this run"
            )

    if color is not None:
        h, w = color.shape[:2]
        for name, arr in (("mask.png", mask), ("confidence.png", confidence)):
            if arr is not None and arr.shape != (h, w):
                fr.problems.append(
                    f"{labels.label_dir(capture) / name}: expected {w}x{h} like the color frame, "
                    f"got {arr.shape[1]}x{arr.shape[0]}"
                )
                mask = None if name == "mask.png" else mask
                confidence = None
        if mask is not None:
            fr.has_mask = True
            values = {int(v) for v in np.unique(mask) if v != 0}
            fr.pixels = {
                _name(fr.objects, v): int(np.count_nonzero(mask == v)) for v in sorted(values)
            }
            try:
                gt = session.read_gt_mask(capture)
            except SessionError as e:
                fr.problems.append(str(e))
                gt = None
            if gt is not None and gt.shape == mask.shape:
                fr.iou = _iou_per_object(mask, gt, fr.objects)
            elif gt is not None:
                fr.problems.append(
                    f"{capture.files['gt_mask']}: shape {gt.shape} differs from mask {mask.shape}"
                )
    # Pictures: the full-size overlay (or the bare frame), framed by status.
    if color is None:
        full = np.full((120, 160, 3), 235, np.uint8)
        cv2.putText(
            full,
            "unreadable",
            (22, 66),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6,
            (90, 90, 90),
            1,
            cv2.LINE_AA,
        )
    else:
        full = overlay(color, mask, confidence) if mask is not None else color.copy()
    border = {REJECTED: REJECTED_RGB, UNLABELED: UNLABELED_RGB}.get(fr.status)
    if fr.problems:
        border = PROBLEM_RGB if border is None else border
    rel = f"frames/{capture.pass_name}/{view_dir(capture.view)}"
    fr.image = f"{rel}.jpg"
    _write_jpeg(out / fr.image, full)
    if color is not None and mask is not None and color.shape[1] > thumb_width:
        # overlay at thumbnail size, so the outline stays one crisp pixel
        small_color = thumbnail(color, thumb_width)
        size = (small_color.shape[1], small_color.shape[0])
        small_mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
        small_conf = (
            None
            if confidence is None
            else cv2.resize(confidence, size, interpolation=cv2.INTER_AREA)
        )
        small = overlay(small_color, small_mask, small_conf)
    else:
        small = thumbnail(full, thumb_width)
    if border is not None:
        small = frame_border(small, border, max(3, small.shape[1] // 60))
    fr.thumb = f"{rel}.thumb.jpg"
    fr.thumb_size = (small.shape[1], small.shape[0])
    _write_jpeg(out / fr.thumb, small)
    return fr, small


def _name(names: list[str], value: int) -> str:
    return names[value - 1] if 0 < value <= len(names) else f"value-{value}"


def _iou_per_object(mask: np.ndarray, gt: np.ndarray, names: list[str]) -> dict[str, float]:
    """IoU of (mask == k) against (gt == k) for every value k either holds (k > 0); a value
    in neither has no IoU."""
    values = sorted(({int(v) for v in np.unique(mask)} | {int(v) for v in np.unique(gt)}) - {0})
    out: dict[str, float] = {}
    for k in values:
        a, b = mask == k, gt == k
        union = int(np.count_nonzero(a | b))
        if union:
            out[_name(names, k)] = int(np.count_nonzero(a & b)) / union
    return out


# ---- statistics ------------------------------------------------------------------------


def _mean(values: Iterable[float | None]) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def _stats(frames: list[FrameReview]) -> dict[str, Any]:
    labeled = [f for f in frames if f.status in (ACCEPTED, REJECTED)]
    accepted = [f for f in labeled if f.status == ACCEPTED]
    return {
        "frames": len(frames),
        "labeled": len(labeled),
        "accepted": len(accepted),
        "rejected": len(labeled) - len(accepted),
        "unlabeled": sum(f.status == UNLABELED for f in frames),
        "with_problems": sum(bool(f.problems) for f in frames),
        "mean_quality": _mean(f.quality for f in labeled),
        "mean_quality_accepted": _mean(f.quality for f in accepted),
        "mean_iou_accepted": _mean(f.mean_iou for f in accepted),
        "mean_iou_labeled": _mean(f.mean_iou for f in labeled),
    }


def _object_stats(frames: list[FrameReview]) -> dict[str, dict[str, Any]]:
    """Per object name: the frames of the rounds it was placed in, and how they fared."""
    out: dict[str, dict[str, Any]] = {}
    for name in dict.fromkeys(n for f in frames for n in f.objects):
        mine = [f for f in frames if name in f.objects]
        labeled = [f for f in mine if f.status in (ACCEPTED, REJECTED)]
        accepted = [f for f in labeled if f.status == ACCEPTED]
        out[name] = {
            "frames": len(mine),
            "labeled": len(labeled),
            "accepted": len(accepted),
            "rejected": len(labeled) - len(accepted),
            "mean_quality": _mean(f.quality for f in labeled),
            "mean_quality_accepted": _mean(f.quality for f in accepted),
            "mean_pixels_accepted": _mean(f.pixels.get(name, 0) for f in accepted),
            "mean_iou_accepted": _mean(f.iou.get(name) for f in accepted),
            "mean_iou_labeled": _mean(f.iou.get(name) for f in labeled),
        }
    return out


def _run_info(meta: dict[str, Any]) -> dict[str, Any]:
    return {k: meta.get(k) for k in ("run", "labeler_version", "created", "config_hash")}


# ---- files -----------------------------------------------------------------------------


def _prepare_out_dir(out: Path, session: Session) -> None:
    out_resolved = out.resolve()
    if out_resolved == session.path.resolve() or session.path.resolve() in out_resolved.parents:
        raise SessionError(
            f"--out {out} is inside the session {session.path}; write the report elsewhere "
            "so the session stays a pure archive"
        )
    if out.exists() and not out.is_dir():
        raise SessionError(f"--out {out} is a file; expected a folder for the report")
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).is_file():
        raise SessionError(
            f"--out {out} exists, is not empty and is not a robolabel review report; "
            "choose a new folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    for sub in ("frames", "sheets"):  # an earlier report's pictures (another run, other frames)
        if (out / MARKER).is_file() and (out / sub).is_dir():
            shutil.rmtree(out / sub)
    atomic_write_bytes(out / MARKER, b"written by `robolabel review`; safe to overwrite\n")


def _write_jpeg(path: Path, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    )
    if not ok:
        raise SessionError(f"could not encode {path} as JPEG")
    atomic_write_bytes(path, buf.tobytes())


def _sheet_cols(n: int) -> int:
    """5 columns for the 3x5 shelf grid, 6 for the 3x6 tote grid, else 5."""
    for cols in (5, 6, 4):
        if n % cols == 0:
            return min(cols, n)
    return min(5, n)


def _sheet_caption(fr: FrameReview) -> str:
    parts = [view_dir(fr.view)]
    if fr.status == REJECTED:
        parts.append(f"REJECTED {fr.reason or ''}".strip())
    elif fr.status == ACCEPTED:
        parts.append(f"q {_fmt(fr.quality)}")
        if fr.mean_iou is not None:
            parts.append(f"IoU {_fmt(fr.mean_iou)}")
    else:
        parts.append(fr.status)
    return " ".join(parts)


# ---- HTML ------------------------------------------------------------------------------

CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 1.2em 2em; color: #222; background: #fff; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; } h2 { margin-top: 1.6em; border-bottom: 1px solid #ccc; }
.meta { color: #555; } .meta code { background: #f3f3f3; padding: 0 3px; }
table { border-collapse: collapse; margin: 0.6em 0; }
th, td { border: 1px solid #ccc; padding: 3px 9px; text-align: right; }
th:first-child, td:first-child { text-align: left; } th { background: #f3f3f3; }
.sheet { display: flex; flex-wrap: wrap; gap: 10px; }
figure { margin: 0; padding: 4px; border: 3px solid transparent; background: #fafafa; }
figure img { display: block; max-width: 100%; height: auto; }
figcaption { font-size: 12px; overflow-wrap: anywhere; }
figure.rejected { border-color: #dc1e1e; background: #fdeaea; }
figure.unlabeled { border-color: #969696; } figure.problem { border-color: #ff8c00; }
.reason { color: #b00000; font-weight: 600; } .problem-text { color: #a05000; }
.swatch { display: inline-block; width: 0.9em; height: 0.9em; vertical-align: -0.1em;
          margin-right: 0.3em; border: 1px solid #555; }
.problems { border: 2px solid #ff8c00; background: #fff5e8; padding: 0.4em 1em; }
nav a { margin-right: 0.8em; }
"""


def _fmt(v: float | None, digits: int = 3) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _stats_row(label: str, s: dict[str, Any], gt: bool) -> str:
    cells = [
        s["frames"],
        s["labeled"],
        s["accepted"],
        s["rejected"],
        _fmt(s["mean_quality"]),
        _fmt(s.get("mean_quality_accepted")),
    ]
    if gt:
        cells += [_fmt(s["mean_iou_accepted"]), _fmt(s["mean_iou_labeled"])]
    return f"<tr><td>{label}</td>" + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>"


def _stats_head(first: str, gt: bool) -> str:
    cols = [
        first,
        "frames",
        "labeled",
        "accepted",
        "rejected",
        "mean quality",
        "mean quality (accepted)",
    ]
    if gt:
        cols += ["mean IoU vs gt (accepted)", "mean IoU vs gt (labeled)"]
    return "<tr>" + "".join(f"<th>{_e(c)}</th>" for c in cols) + "</tr>"


def _swatch(value: int) -> str:
    r, g, b = palette_color(value)
    return f'<span class="swatch" style="background: rgb({r},{g},{b})"></span>'


def _figure(fr: FrameReview) -> str:
    classes = [fr.status] + (["problem"] if fr.problems else [])
    w, h = fr.thumb_size or (THUMB_WIDTH, 0)
    lines = [f"<b>{_e(view_dir(fr.view))}</b>"]
    if fr.status in (ACCEPTED, REJECTED):
        lines[0] += f" · {fr.status} · quality {_fmt(fr.quality)}"
    if fr.iou:
        lines.append("IoU vs gt " + ", ".join(f"{_e(n)} {_fmt(v)}" for n, v in fr.iou.items()))
    if fr.status == REJECTED:
        lines.append(f'<span class="reason">rejected: {_e(fr.reason or "no reason given")}</span>')
    if fr.status == UNLABELED:
        lines.append("not labeled by this run (no label.json)")
    if fr.status in (ACCEPTED, REJECTED) and not fr.has_mask:
        lines.append("no mask")
    lines += [f'<span class="problem-text">{_e(p)}</span>' for p in fr.problems]
    alt = f"{fr.pass_name} {view_dir(fr.view)} {fr.status}"
    return (
        f'<figure class="{" ".join(classes)}" id="{_e(fr.pass_name)}-{_e(view_dir(fr.view))}"'
        f' style="width: {max(w, 180)}px">'
        f'<a href="{_e(fr.image)}"><img src="{_e(fr.thumb)}" width="{w}" height="{h}" alt="{_e(alt)}"></a>'
        f"<figcaption>{'<br>'.join(lines)}</figcaption></figure>"
    )


def _render(
    session: Session,
    labels: LabelsRun,
    summary: dict[str, Any],
    rounds: dict[str, dict[str, Any]],
    frames: list[FrameReview],
    has_run_json: bool,
) -> str:
    gt = bool(summary["ground_truth"])
    info = summary["run_info"]
    title = f"robolabel review: {session.path.name} / {labels.name}"
    workcell = session.meta.get("workcell", {})
    p: list[str] = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="generator" content="robolabel review">',
        f"<title>{_e(title)}</title><style>{CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        '<p class="meta">',
        f"session <code>{_e(session.path)}</code> · workcell {_e(workcell.get('kind', '?'))} "
        f"<code>{_e(workcell.get('id', '?'))}</code> · "
        f"{'simulated' if session.simulated else 'real'} · "
        f"{summary['background_frames']} background frames<br>",
        f"labels run <code>{_e(labels.name)}</code>"
        f" · labeler {_e(info.get('labeler_version') or '?')}"
        f" · created {_e(info.get('created') or '?')}"
        f" · config <code>{_e((info.get('config_hash') or '?')[:12])}</code>"
        + (' · <a href="run.json">run.json</a>' if has_run_json else "")
        + ' · <a href="summary.json">summary.json</a>',
        f"<br>report written {_e(time.strftime('%Y-%m-%d %H:%M:%S'))}</p>",
    ]
    if not gt:
        p.append('<p class="meta">No simulator ground truth (gt/) in this session: no IoU.</p>')
    problems = [(r, msg) for r, info_r in rounds.items() for msg in info_r["problems"]]
    problems += [(f"{f.pass_name} {view_dir(f.view)}", msg) for f in frames for msg in f.problems]
    if problems:
        p.append(f'<div class="problems"><b>{len(problems)} problem(s)</b><ul>')
        p += [f"<li>{_e(where)}: {_e(msg)}</li>" for where, msg in problems]
        p.append("</ul></div>")
    if rounds:
        p.append(
            "<nav>rounds: " + "".join(f'<a href="#{_e(r)}">{_e(r)}</a>' for r in rounds) + "</nav>"
        )

    p.append('<h2 id="statistics">Statistics</h2><table>')
    p.append(_stats_head("", gt))
    p.append(_stats_row("session", summary["session_stats"], gt))
    p.append("</table><table>")
    p.append(_stats_head("object", gt))
    p += [_stats_row(_e(name), s, gt) for name, s in summary["objects"].items()]
    p.append("</table><table>")
    p.append(_stats_head("round", gt))
    p += [_stats_row(f'<a href="#{_e(r)}">{_e(r)}</a>', s, gt) for r, s in rounds.items()]
    p.append("</table>")
    if not rounds:
        p.append("<p>This session has no object rounds yet.</p>")

    by_round: dict[str, list[FrameReview]] = {}
    for f in frames:
        by_round.setdefault(f.pass_name, []).append(f)
    for r, info_r in rounds.items():
        legend = (
            " ".join(f"{_swatch(k + 1)}{_e(n)}" for k, n in enumerate(info_r["objects"]))
            or "no objects recorded"
        )
        s = info_r
        p.append(f'<h2 id="{_e(r)}">{_e(r)}</h2>')
        p.append(
            f'<p class="meta">objects: {legend}'
            + (f" · note: {_e(info_r['note'])}" if info_r["note"] else "")
            + f" · {s['accepted']} of {s['frames']} frames accepted, {s['rejected']} rejected"
            + (f", {s['unlabeled']} not labeled" if s["unlabeled"] else "")
            + f" · mean quality {_fmt(s['mean_quality'])}"
            + (f" · mean IoU (accepted) {_fmt(s['mean_iou_accepted'])}" if gt else "")
            + (
                f' · <a href="{_e(info_r["sheet"])}">contact sheet image</a>'
                if info_r["sheet"]
                else ""
            )
            + "</p>"
        )
        p.append('<div class="sheet">')
        p += [_figure(f) for f in by_round.get(r, [])]
        p.append("</div>")
    p.append("</body></html>\n")
    return "\n".join(p)


def summary_line(index: Path) -> str:
    """One line for the CLI from a written report's summary.json."""
    summary = json.loads((Path(index).parent / "summary.json").read_text())
    s = summary["session_stats"]
    line = (
        f"{summary['run']}: {s['accepted']} of {s['frames']} frames accepted, "
        f"{s['rejected']} rejected"
        + (f", {s['unlabeled']} not labeled" if s["unlabeled"] else "")
        + f"; mean quality {_fmt(s['mean_quality'])}"
    )
    if summary["ground_truth"]:
        line += f"; mean IoU vs gt (accepted) {_fmt(s['mean_iou_accepted'])}"
    if s["with_problems"]:
        line += f"; {s['with_problems']} frame(s) with problems (see the report)"
    return line
