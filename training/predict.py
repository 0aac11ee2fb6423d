"""Predict with a trained model: masks, per-class probabilities and overlay sheets.

    predictor = Predictor(Path("model/"))
    probs = predictor.probabilities([color], [depth])[0]   # (C, H, W) float32, sums to 1
    summary = predict(Path("model/"), Path("session/"), Path("pred/"))

Inputs: a session (every object capture, named <round>__view-XX, one sheet per round) or a
folder of images: the `robolabel import images` layouts (color/NAME.png + depth/NAME.png, or
NAME.color.png + NAME.depth.png, depth in units of camera.json's depth_scale, default 1 mm),
or for an rgb model any *.png / *.jpg colour images. Frames are shrunk to the model's input
size as in training, and the logits are resized back (bilinear) to the frame's size before
the softmax. Written to a new folder OUT:

    masks/NAME.png       (H, W) uint8 class index per pixel (model.json "classes")
    probs/NAME.npz       "probs": (C, H, W) uint8 probability x 255 of each class, "classes"
    overlays/GROUP.png   contact sheets: each frame with its predicted classes tinted
    predictions.json     the model, the classes, and per frame its files and class pixels
"""

from __future__ import annotations

import io
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from datasets.atomic import atomic_write_bytes, atomic_write_json
from datasets.errors import SessionError
from datasets.png import png16_to_depth, read_png, write_png
from datasets.session import Session, view_dir
from training.errors import TrainingError
from training.model_dir import load_model
from training.net import prepare_input
from training.shards import shrink_depth

BATCH = 8
SHEET_TILE_WIDTH = 256
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
CAMERA_FILES = (
    "camera.json",
    "camera.yaml",
    "camera.yml",
    "intrinsics.json",
    "intrinsics.yaml",
    "intrinsics.yml",
)


class Predictor:
    """A trained model loaded for inference (eval mode, no gradients)."""

    def __init__(self, model_dir: Path, device: str = "cpu"):
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise TrainingError(
                f"--device {device}: this PyTorch has no CUDA device; use --device cpu"
            )
        self.net, self.record = load_model(Path(model_dir), device=device)
        self.classes: list[str] = list(self.record["classes"])
        size = self.record["input_size"]
        self.size = (int(size["width"]), int(size["height"]))
        self.rgbd = self.record["inputs"] == "rgbd"

    def logits(self, colors: list[np.ndarray], depths: list[np.ndarray | None]) -> torch.Tensor:
        """(B, C, h, w) logits at the network's size of (H, W, 3) uint8 RGB frames and, for an
        rgbd model, their (H, W) depth in meters."""
        rgb = np.stack(
            [
                cv2.resize(c, self.size, interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
                for c in colors
            ]
        )
        x = torch.from_numpy(rgb).to(self.device).float() / 255.0
        if self.rgbd:
            if any(d is None for d in depths):
                raise TrainingError(
                    "this model takes RGB-D input (inputs rgbd): every frame needs its depth"
                )
            shrunk = [shrink_depth(d, self.size) for d in depths]
            depth = torch.from_numpy(np.stack([s[0] for s in shrunk])).to(self.device)
            valid = torch.from_numpy(np.stack([s[1] for s in shrunk])).to(self.device)
            x = prepare_input(x, depth, valid)
        else:
            x = prepare_input(x)
        with torch.no_grad():
            return self.net(x)

    def probabilities(
        self, colors: list[np.ndarray], depths: list[np.ndarray | None]
    ) -> list[np.ndarray]:
        """(C, H, W) float32 class probabilities of each frame, at the frame's own size."""
        logits = self.logits(colors, depths)
        out = []
        for i, c in enumerate(colors):
            up = F.interpolate(
                logits[i : i + 1], size=c.shape[:2], mode="bilinear", align_corners=False
            )
            out.append(torch.softmax(up[0], 0).cpu().numpy())
        return out


@dataclass
class InputFrame:
    name: str  # file stem of its outputs
    group: str  # its contact sheet
    caption: str
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray | None  # (H, W) float32 meters, 0 = no return; None: colour only


def _first(folder: Path, names: tuple[str, ...]) -> Path | None:
    return next((folder / n for n in names if (folder / n).is_file()), None)


def iter_inputs(source: Path) -> tuple[int, Iterator[InputFrame]]:
    """(count, frames) of a session or an image folder (see the module docstring)."""
    source = Path(source)
    if Session.is_session(source):
        session = Session.open(source)
        captures = session.object_captures()
        if not captures:
            raise TrainingError(f"{source}: the session has no object captures to predict")

        def frames() -> Iterator[InputFrame]:
            for c in captures:
                f = session.read_frame(c)
                yield InputFrame(
                    f"{c.pass_name}__{view_dir(c.view)}",
                    c.pass_name,
                    view_dir(c.view),
                    f.color,
                    f.depth,
                )

        return len(captures), frames()
    if not source.is_dir():
        raise TrainingError(f"{source}: no such session or image folder")
    from datasets.importers.images import DEFAULT_IMAGE_DEPTH_SCALE, frame_files, read_camera

    pairs = frame_files(source)
    if pairs:
        cam = _first(source, CAMERA_FILES)
        scale = (
            float(read_camera(cam)[1].get("depth_scale", DEFAULT_IMAGE_DEPTH_SCALE))
            if cam
            else DEFAULT_IMAGE_DEPTH_SCALE
        )

        def paired() -> Iterator[InputFrame]:
            for i, (name, (color, depth)) in enumerate(sorted(pairs.items())):
                d = png16_to_depth(read_png(depth, "depth"), scale) if depth.is_file() else None
                yield InputFrame(name, f"sheet-{i // 20:03d}", name, read_png(color, "color"), d)

        return len(pairs), paired()
    images = sorted(
        p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
    )
    if not images:
        raise TrainingError(
            f"{source}: expected a session, color/NAME.png + depth/NAME.png, NAME.color.png + "
            "NAME.depth.png, or *.png / *.jpg colour images"
        )

    def plain() -> Iterator[InputFrame]:
        for i, p in enumerate(images):
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise TrainingError(f"{p}: not a readable image")
            yield InputFrame(
                p.stem, f"sheet-{i // 20:03d}", p.stem, cv2.cvtColor(img, cv2.COLOR_BGR2RGB), None
            )

    return len(images), plain()


@dataclass
class PredictSummary:
    out: Path
    frames: list[dict[str, Any]] = field(default_factory=list)
    sheets: list[Path] = field(default_factory=list)
    seconds: float = 0.0


def _sheet(tiles: list[tuple[np.ndarray, str]]) -> np.ndarray:
    from datasets.overlay import contact_sheet

    cols = 5 if len(tiles) > 4 else len(tiles)
    return contact_sheet([t[0] for t in tiles], cols, [t[1] for t in tiles])


def predict(
    model_dir: Path,
    source: Path,
    out: Path,
    device: str = "cpu",
    on_frame: Any = None,
) -> PredictSummary:
    """Predict every frame of `source` into the new folder `out`; on_frame(done, total)."""
    from datasets.overlay import overlay, thumbnail

    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise TrainingError(f"{out} already exists and is not empty; choose a new --out")
    predictor = Predictor(Path(model_dir), device)
    total, frames = iter_inputs(Path(source))
    classes = predictor.classes
    summary = PredictSummary(out)
    tiles: dict[str, list[tuple[np.ndarray, str]]] = {}
    t0 = time.perf_counter()

    def flush(batch: list[InputFrame]) -> None:
        probs = predictor.probabilities([f.color for f in batch], [f.depth for f in batch])
        for f, p in zip(batch, probs, strict=True):
            mask = p.argmax(0).astype(np.uint8)
            write_png(out / "masks" / f"{f.name}.png", mask)
            q = np.round(p * 255).astype(np.uint8)
            buf = io.BytesIO()
            np.savez_compressed(buf, probs=q, classes=np.array(classes))
            atomic_write_bytes(out / "probs" / f"{f.name}.npz", buf.getvalue())
            counts = np.bincount(mask.ravel(), minlength=len(classes))
            present = {classes[k]: int(n) for k, n in enumerate(counts) if k and n}
            summary.frames.append(
                {
                    "name": f.name,
                    "mask": f"masks/{f.name}.png",
                    "probs": f"probs/{f.name}.npz",
                    "pixels": present,
                }
            )
            small = thumbnail(f.color, SHEET_TILE_WIDTH)
            h, w = small.shape[:2]
            tint = overlay(small, cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST))
            top = max(present, key=present.get) if present else "background"
            tiles.setdefault(f.group, []).append((tint, f"{f.caption} {top}"))
            if on_frame is not None:
                on_frame(len(summary.frames), total)

    batch: list[InputFrame] = []
    try:
        for f in frames:
            if predictor.rgbd and f.depth is None:
                raise TrainingError(
                    f"{source}: {f.name} has no depth image, and the model takes RGB-D input "
                    "(inputs rgbd); give color/depth pairs"
                )
            batch.append(f)
            if len(batch) == BATCH:
                flush(batch)
                batch = []
        if batch:
            flush(batch)
    except SessionError as e:
        raise TrainingError(str(e)) from None
    for group, group_tiles in tiles.items():
        path = out / "overlays" / f"{group}.png"
        write_png(path, _sheet(group_tiles))
        summary.sheets.append(path)
    summary.seconds = time.perf_counter() - t0
    atomic_write_json(
        out / "predictions.json",
        {
            "model": str(Path(model_dir).resolve()),
            "source": str(Path(source).resolve()),
            "classes": classes,
            "input_size": predictor.record["input_size"],
            "frames": summary.frames,
            "overlays": [str(p.relative_to(out)) for p in summary.sheets],
            "seconds": round(summary.seconds, 3),
        },
    )
    return summary
