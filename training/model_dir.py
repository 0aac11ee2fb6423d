"""A model folder (`robolabel train --out MODEL_DIR`):

    model.json      what the model is and where it came from: classes (index = class id,
                    0 = background), inputs, input size, architecture and parameter count,
                    the train config and its hash, the shards (path and index.json sha256)
                    with the labels runs and labeler config hashes they were exported from,
                    epochs done, per-epoch loss / time / throughput
    model.pt        the weights after the last finished epoch (a torch state_dict)
    checkpoint.pt   weights, optimiser state and epoch, for `robolabel train --resume`

Each file is written atomically after every epoch (checkpoint.pt first: it is the truth on
resume), so a run killed at any moment resumes from its last finished epoch.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

from datasets.atomic import atomic_write_bytes, atomic_write_json
from training.errors import TrainingError

SCHEMA = "robolabel.model/1"
MODEL_JSON = "model.json"
WEIGHTS = "model.pt"
CHECKPOINT = "checkpoint.pt"


def refuse_existing(out: Path) -> None:
    """A new model folder must not exist or be empty (models are never overwritten)."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise TrainingError(
            f"{out} already exists and is not empty; choose a new --out, or continue that "
            f"training with `robolabel train --resume {out}`"
        )


def read_record(model_dir: Path) -> dict[str, Any]:
    """model.json of a model folder, checked for its schema."""
    path = Path(model_dir) / MODEL_JSON
    if not path.is_file():
        raise TrainingError(
            f"{model_dir}: no {MODEL_JSON}; expected the --out folder of `robolabel train`"
        )
    try:
        record = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TrainingError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(record, dict) or record.get("schema") != SCHEMA:
        got = record.get("schema") if isinstance(record, dict) else None
        raise TrainingError(f"{path}: expected schema {SCHEMA!r}, got {got!r}")
    return record


def write_record(model_dir: Path, record: dict[str, Any]) -> None:
    atomic_write_json(Path(model_dir) / MODEL_JSON, record)


def check_classes(record: dict[str, Any], classes: list[str], what: str, model_dir: Path) -> None:
    """Refuse a model made for other classes than `classes` (those of `what`)."""
    mine = list(record.get("classes", []))
    if mine != list(classes):
        extra = [c for c in classes if c not in mine]
        missing = [c for c in mine if c not in classes]
        detail = []
        if extra:
            detail.append(f"{what} adds {extra}")
        if missing:
            detail.append(f"lacks {missing}")
        if not detail:
            detail.append("in another order")
        raise TrainingError(
            f"{Path(model_dir) / MODEL_JSON}: the model was made for classes {mine[1:]}, "
            f"{what} has {list(classes)[1:]} ({', '.join(detail)}); train a new model on them"
        )


def _save(path: Path, obj: Any) -> None:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def _load(path: Path) -> Any:
    import torch

    if not path.is_file():
        raise TrainingError(f"{path}: file is missing")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a damaged file
        raise TrainingError(
            f"{path}: not a readable torch file ({type(e).__name__}: {e})"
        ) from None


def save_epoch(model_dir: Path, checkpoint: dict[str, Any], record: dict[str, Any]) -> None:
    """checkpoint.pt, then model.pt, then model.json (each atomically)."""
    model_dir = Path(model_dir)
    _save(model_dir / CHECKPOINT, checkpoint)
    _save(model_dir / WEIGHTS, checkpoint["model"])
    write_record(model_dir, record)


def load_checkpoint(model_dir: Path) -> dict[str, Any]:
    return _load(Path(model_dir) / CHECKPOINT)


def build_net(record: dict[str, Any]) -> Any:
    """An untrained network of the architecture model.json describes."""
    from training.net import UNet

    arch = record["architecture"]
    return UNet(int(arch["in_channels"]), len(record["classes"]), list(arch["channels"]))


def load_model(
    model_dir: Path, classes: list[str] | None = None, device: str = "cpu"
) -> tuple[Any, dict[str, Any]]:
    """(network in eval mode on `device`, model.json) of a trained model; with `classes`, a
    model made for other classes is refused."""
    record = read_record(model_dir)
    if classes is not None:
        check_classes(record, classes, "the data", model_dir)
    if not record.get("epochs_done"):
        raise TrainingError(
            f"{Path(model_dir) / MODEL_JSON}: no finished epoch yet; nothing to predict with"
        )
    net = build_net(record)
    state = _load(Path(model_dir) / WEIGHTS)
    try:
        net.load_state_dict(state)
    except (RuntimeError, KeyError) as e:
        raise TrainingError(
            f"{Path(model_dir) / WEIGHTS}: weights do not fit the architecture in model.json ({str(e).splitlines()[0]})"
        ) from None
    return net.to(device).eval(), record
