"""predict: masks that overlap the labels of training frames, probabilities, overlays."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from benchmarks.accuracy import iou_f
from datasets.labels import open_run
from datasets.session import Session
from robolabel import app
from training.config import AugmentConfig, TrainConfig
from training.errors import TrainingError
from training.predict import Predictor, predict
from training.train import train

CONFIG = dict(width=64, height=48, channels=[8, 16, 32], batch_size=4, threads=1, lr=1e-2)


@pytest.fixture(scope="module")
def model(shards, tmp_path_factory) -> Path:
    """Trained to fit the 12 tiny frames (no augmentation)."""
    out = tmp_path_factory.mktemp("model") / "m"
    config = TrainConfig(
        **CONFIG, epochs=40, augment=AugmentConfig(flip=False, jitter=0.0, crop=1.0)
    )
    train([shards], out, config)
    return out


def test_predict_on_training_frames_overlaps_their_labels(model, shards, tmp_path):
    session = shards.parent / "session"
    summary = predict(model, session, tmp_path / "pred")
    run = open_run(Session.open(session))
    classes = json.loads((model / "model.json").read_text())["classes"]
    ious = []
    for lf in run.frames():
        name = f"{lf.pass_name}__view-{lf.view:02d}"
        mask = cv2.imread(str(tmp_path / "pred" / "masks" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        label = lf.mask()
        assert mask.shape == label.shape and mask.dtype == np.uint8
        for o in lf.objects:  # the class of the label's object k, at the label's pixels
            ious.append(iou_f(mask == classes.index(o["name"]), label == o["value"])[0])
        probs = np.load(tmp_path / "pred" / "probs" / f"{name}.npz")
        assert list(probs["classes"]) == classes
        p = probs["probs"]
        assert p.shape == (len(classes), *label.shape) and p.dtype == np.uint8
        assert np.abs(p.astype(int).sum(0) - 255).max() <= len(classes)  # sums to 1
        assert (p.argmax(0) == mask).mean() > 0.99  # (ties after rounding may differ)
    assert len(ious) == 24 and np.mean(ious) > 0.6, ious
    record = json.loads((tmp_path / "pred" / "predictions.json").read_text())
    assert record["classes"] == classes and len(record["frames"]) == 12 == len(summary.frames)
    sheets = sorted(p.name for p in (tmp_path / "pred" / "overlays").iterdir())
    assert sheets == [f"round-00{i}.png" for i in range(4)]


def test_predict_an_image_folder_and_refuse_a_used_out(model, shards, tmp_path):
    session = Session.open(shards.parent / "session")
    images = tmp_path / "images"
    images.mkdir()
    for c in session.object_captures()[:3]:
        f = session.read_frame(c)
        cv2.imwrite(
            str(images / f"{c.pass_name}-{c.view}.jpg"), cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR)
        )
    summary = predict(model, images, tmp_path / "pred")
    assert [f["name"] for f in summary.frames] == ["round-000-0", "round-000-1", "round-000-2"]
    assert (tmp_path / "pred" / "overlays" / "sheet-000.png").is_file()
    with pytest.raises(TrainingError, match="already exists and is not empty; choose a new --out"):
        predict(model, images, tmp_path / "pred")
    (tmp_path / "empty").mkdir()
    with pytest.raises(TrainingError, match="empty: expected a session, color/NAME.png"):
        predict(model, tmp_path / "empty", tmp_path / "p2")
    with pytest.raises(TrainingError, match="nothing-here: no such session or image folder"):
        predict(model, tmp_path / "nothing-here", tmp_path / "p2")


def test_predictor_probabilities_sum_to_one(model, shards):
    session = Session.open(shards.parent / "session")
    f = session.read_frame(session.object_captures()[0])
    p = Predictor(model).probabilities([f.color], [f.depth])[0]
    assert p.shape == (3, 48, 64) and p.dtype == np.float32
    np.testing.assert_allclose(p.sum(0), 1.0, atol=1e-5)


def test_cli_train_predict_and_resume(shards, tmp_path):
    runner = CliRunner()
    out = tmp_path / "m"
    args = ["train", str(shards), "--out", str(out), "--size", "64x48", "--epochs", "2",
            "--batch-size", "4", "--threads", "1", "--workers", "0"]  # fmt: skip
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert f"{out}: 2/2 epochs on 12 frames at 64x48, 3 classes" in r.output
    r = runner.invoke(app, ["train", "--resume", str(out)])
    assert r.exit_code == 1 and "all 2 epochs are done; nothing to resume" in r.output
    r = runner.invoke(
        app, ["predict", str(out), str(shards.parent / "session"), "--out", str(tmp_path / "p")]
    )
    assert r.exit_code == 0, r.output
    assert "12 frames predicted" in r.output and (tmp_path / "p" / "predictions.json").is_file()


def test_cli_train_config_file(shards, tmp_path):
    toml = tmp_path / "train.toml"
    toml.write_text("[train]\nepochs = 1\nbatch_size = 6\nchannels = [8, 16]\nbinary = true\n")
    out = tmp_path / "m"
    args = ["train", str(shards), "--out", str(out), "--config", str(toml), "--size", "32x24",
            "--workers", "0", "--threads", "1"]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    config = json.loads((out / "model.json").read_text())["config"]
    assert (config["epochs"], config["batch_size"], config["channels"], config["binary"]) == (
        1,
        6,
        [8, 16],
        True,
    )
    assert (config["width"], config["height"], config["threads"]) == (32, 24, 1)  # the flags win
    toml.write_text("[trian]\nepochs = 1\n")
    r = CliRunner().invoke(app, [*args[:3], str(tmp_path / "m2"), *args[4:]])
    assert r.exit_code == 1 and "expected a [train] table" in r.output


def test_an_rgbd_model_needs_depth(shards, tmp_path):
    train([shards], tmp_path / "m", TrainConfig(**CONFIG, epochs=1, inputs="rgbd"))
    session = Session.open(shards.parent / "session")
    images = tmp_path / "images"
    images.mkdir()
    c = session.object_captures()[0]
    cv2.imwrite(str(images / "a.png"), cv2.cvtColor(session.read_frame(c).color, cv2.COLOR_RGB2BGR))
    with pytest.raises(
        TrainingError, match=r"images: a has no depth image, and the model takes RGB-D input"
    ):
        predict(tmp_path / "m", images, tmp_path / "pred")
    assert not (tmp_path / "pred").exists()
    summary = predict(
        tmp_path / "m", shards.parent / "session", tmp_path / "pred"
    )  # sessions have depth
    assert len(summary.frames) == 12
