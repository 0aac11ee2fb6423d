"""Bad input to `train`: one clear line naming the file, nothing written or overwritten."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from robolabel import app
from tests.training.conftest import make_export
from training.config import TrainConfig
from training.errors import TrainingError
from training.train import train

TINY = dict(width=64, height=48, channels=[8, 16, 32], batch_size=4, threads=1, epochs=1)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_shards_of_two_class_lists(shards, other_shards, tmp_path):
    with pytest.raises(TrainingError) as e:
        train([shards, other_shards], tmp_path / "m", TrainConfig(**TINY))
    assert str(e.value) == (
        f"{other_shards / 'index.json'}: objects ['box', 'can'] differ from ['bottle', 'box'] in "
        f"{shards / 'index.json'}; export the sessions together (one object table) to train on both"
    )
    assert not (tmp_path / "m").exists()


def test_an_empty_split(tmp_path):
    empty = make_export(tmp_path / "e", min_quality=0.95)  # every frame has quality 0.9
    with pytest.raises(TrainingError) as e:
        train([empty], tmp_path / "m", TrainConfig(**TINY))
    assert str(e.value) == (
        f"{empty / 'index.json'}: split 'train' has no frames (left out at export: 12 below min "
        "quality); export labeled sessions, or lower --min-quality"
    )
    with pytest.raises(TrainingError, match=r"no split 'val' \(splits: train\); pass --split"):
        train([empty], tmp_path / "m", TrainConfig(**TINY, split="val"))
    assert not (tmp_path / "m").exists()


def test_a_truncated_shard(shards, tmp_path):
    copy = tmp_path / "shards"
    shutil.copytree(shards, copy)
    shard = next(copy.rglob("*.h5"))
    size = shard.stat().st_size
    shard.write_bytes(shard.read_bytes()[: size // 2])
    with pytest.raises(TrainingError) as e:
        train([copy], tmp_path / "m", TrainConfig(**TINY))
    assert str(e.value) == (
        f"{shard}: {size // 2} bytes, index.json records {size} (truncated or changed); export again"
    )
    # without the size record (an older index), the reader names the shard it cannot open
    index = json.loads((copy / "index.json").read_text())
    for s in index["splits"]["train"]["shards"]:
        del s["bytes"]
    (copy / "index.json").write_text(json.dumps(index))
    with pytest.raises(
        TrainingError, match=rf"^{shard}: cannot open HDF5 shard \(.*truncated file"
    ):
        train([copy], tmp_path / "m", TrainConfig(**TINY))
    assert not (tmp_path / "m").exists()


def test_not_an_export(tmp_path):
    with pytest.raises(
        TrainingError,
        match=r"no index.json; expected the --out folder of `robolabel export --format hdf5`",
    ):
        train([tmp_path], tmp_path / "m", TrainConfig(**TINY))
    (tmp_path / "index.json").write_text(json.dumps({"format": "coco", "splits": {}}))
    with pytest.raises(TrainingError, match="expected an hdf5 export, got format 'coco'"):
        train([tmp_path], tmp_path / "m", TrainConfig(**TINY))


def test_a_model_folder_is_never_overwritten(shards, tmp_path):
    out = tmp_path / "m"
    train([shards], out, TrainConfig(**TINY))
    before = _files(out)
    with pytest.raises(
        TrainingError,
        match=f"{out} already exists and is not empty; choose a new --out, or continue",
    ):
        train([shards], out, TrainConfig(**TINY))
    assert _files(out) == before


def test_cli_errors_are_one_red_line(shards, other_shards, tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["train", str(shards), str(other_shards), "--out", str(tmp_path / "m")])
    assert r.exit_code == 1
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "differ from" in lines[0] and "Traceback" not in r.output
    r = runner.invoke(app, ["train", "--resume", str(tmp_path / "m"), "--epochs", "3"])
    assert r.exit_code == 1 and "--resume takes its options from" in r.output
    r = runner.invoke(app, ["train", str(shards), "--out", str(tmp_path / "m"), "--size", "big"])
    assert r.exit_code == 1 and "--size: expected WIDTHxHEIGHT like 160x120, got 'big'" in r.output
    r = runner.invoke(
        app, ["train", str(shards), "--out", str(tmp_path / "m"), "--device", "cuda:7"]
    )
    assert r.exit_code == 1
    assert "no CUDA device" in r.output or "cuda:7" in r.output
    assert not (tmp_path / "m").exists() or not any((tmp_path / "m").iterdir())
