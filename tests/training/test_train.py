"""Training: the loss falls, resume gives the weights of an uninterrupted run, model.json
records what the model is and refuses other classes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from training.config import AugmentConfig, TrainConfig
from training.errors import TrainingError
from training.model_dir import load_model
from training.net import UNet, parameter_count, prepare_input
from training.progress import NoProgress
from training.shards import load_frames, open_exports
from training.train import class_weights, resume, train, weighted_loss

TINY = dict(width=64, height=48, channels=[8, 16, 32], batch_size=4, threads=1, lr=1e-2)


def _loss_on(net, frames, config: TrainConfig) -> float:
    """The training loss of every frame, without augmentation, in eval mode."""
    net.eval()
    rgb = torch.from_numpy(frames.rgb).float() / 255.0
    target = torch.from_numpy(frames.target).long()
    weight = torch.from_numpy(frames.weight).float() / 255.0
    per_class = class_weights(frames.target, 3, config.class_balance)
    with torch.no_grad():
        return float(
            weighted_loss(net(prepare_input(rgb)), target, weight, config.min_weight, per_class)
        )


def test_a_tiny_run_lowers_the_loss_on_a_fixed_batch(shards, tmp_path):
    config = TrainConfig(**TINY, epochs=15, augment=AugmentConfig(flip=False, jitter=0.0, crop=1.0))
    frames = load_frames(open_exports([shards]), "train", (64, 48), binary=False)
    torch.manual_seed(config.seed)
    before = _loss_on(UNet(3, 3, config.channels), frames, config)
    result = train([shards], tmp_path / "m", config)
    net, record = load_model(tmp_path / "m")
    after = _loss_on(net, frames, config)
    assert after < 0.5 * before, (before, after)
    losses = [h["loss"] for h in record["history"]]
    assert losses[-1] < losses[0]
    assert result.record["epochs_done"] == 15 and record["complete"]


class _StopAt(NoProgress):
    """Ctrl-C in the middle of an epoch (after `steps` steps in all)."""

    def __init__(self, steps: int):
        self.left = steps

    def step(self, epoch, loss, frames_per_s):
        self.left -= 1
        if self.left == 0:
            raise KeyboardInterrupt


@pytest.mark.parametrize("stop_at", [5, 2])  # in epoch 2, in epoch 1 (no checkpoint yet)
def test_checkpoint_and_resume_give_the_weights_of_an_uninterrupted_run(shards, tmp_path, stop_at):
    config = TrainConfig(**TINY, epochs=3)  # 12 frames / 4 = 3 steps per epoch
    whole = train([shards], tmp_path / "whole", config)
    with pytest.raises(KeyboardInterrupt):
        train([shards], tmp_path / "cut", config, progress=_StopAt(stop_at))
    record = json.loads((tmp_path / "cut" / "model.json").read_text())
    assert record["epochs_done"] == (stop_at - 1) // 3 and not record["complete"]
    assert (tmp_path / "cut" / "checkpoint.pt").is_file() == (stop_at > 3)
    resumed = resume(tmp_path / "cut")
    a = torch.load(tmp_path / "whole" / "model.pt", weights_only=True)
    b = torch.load(tmp_path / "cut" / "model.pt", weights_only=True)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert [h["loss"] for h in whole.record["history"]] == [
        h["loss"] for h in resumed.record["history"]
    ]
    with pytest.raises(TrainingError, match="all 3 epochs are done; nothing to resume"):
        resume(tmp_path / "cut")


def test_model_json_records_the_model_and_its_sources(shards, tmp_path):
    train([shards], tmp_path / "m", TrainConfig(**TINY, epochs=1, inputs="rgbd"))
    r = json.loads((tmp_path / "m" / "model.json").read_text())
    index = (shards / "index.json").read_bytes()
    import hashlib

    assert r["classes"] == ["background", "bottle", "box"]
    assert r["inputs"] == "rgbd" and r["architecture"]["in_channels"] == 5
    assert r["input_size"] == {"width": 64, "height": 48}
    assert r["shards"][0]["index_sha256"] == hashlib.sha256(index).hexdigest()
    assert r["labels"] == {"runs": ["run-a"], "config_hashes": ["0" * 64]}
    assert r["frames"] == {"split": "train", "available": 12, "used": 12}
    assert r["config_hash"] == TrainConfig(**TINY, epochs=1, inputs="rgbd").run_hash()
    net, _ = load_model(tmp_path / "m")
    assert parameter_count(net) == r["architecture"]["parameters"]


def test_model_json_refuses_a_model_made_for_other_classes(shards, other_shards, tmp_path):
    config = TrainConfig(**TINY, epochs=2)
    with pytest.raises(KeyboardInterrupt):
        train([shards], tmp_path / "m", config, progress=_StopAt(4))
    before = {p.name: p.read_bytes() for p in (tmp_path / "m").iterdir()}
    with pytest.raises(
        TrainingError,
        match=r"model.json: the model was made for classes \['bottle', 'box'\], .* has \['box', 'can'\] \(.* adds \['can'\], lacks \['bottle'\]\)",
    ):
        resume(tmp_path / "m", shards=[other_shards])
    with pytest.raises(TrainingError, match="made for classes"):
        load_model(tmp_path / "m", classes=["background", "box", "can"])
    assert {p.name: p.read_bytes() for p in (tmp_path / "m").iterdir()} == before


def test_binary_and_fraction(shards, tmp_path):
    r = train(
        [shards], tmp_path / "m", TrainConfig(**TINY, epochs=1, binary=True, fraction=0.25)
    ).record
    assert r["classes"] == ["background", "object"]
    assert r["frames"] == {"split": "train", "available": 12, "used": 3}
    assert r["history"][0]["frames"] == 3


def test_steps_per_epoch_fix_the_budget(shards, tmp_path):
    r = train(
        [shards], tmp_path / "m", TrainConfig(**TINY, epochs=1, fraction=0.25, steps_per_epoch=5)
    ).record
    assert r["history"][0]["frames"] == 20  # 5 batches of 4 from 3 frames


def test_class_weights():
    target = np.zeros((1, 10, 10), np.uint8)
    target[0, :1, :4] = 1  # 4 px
    target[0, 1:2, :] = 2  # 10 px
    w = class_weights(target, 4, 0.5)
    assert w[3] == 1.0  # absent
    np.testing.assert_allclose(w[:3].numpy(), np.sqrt([10 / 86, 10 / 4, 10 / 10]), rtol=1e-5)
    assert torch.equal(class_weights(target, 4, 0.0), torch.ones(4))


def test_config_errors():
    for kwargs, message in [
        ({"inputs": "rgbt"}, "inputs must be one of rgb, rgbd"),
        ({"fraction": 0.0}, r"fraction must be in \(0, 1\]"),
        ({"channels": [8]}, "channels must list >= 2"),
        ({"width": 8}, "at least 16x16"),
    ]:
        with pytest.raises(TrainingError, match=message):
            TrainConfig(**kwargs)
    with pytest.raises(TrainingError, match=r"unknown train option\(s\) \['speed'\]"):
        TrainConfig.from_dict({"speed": 1})


def test_unet_any_size_and_parameter_count():
    net = UNet(5, 19, [12, 24, 48, 96, 192])
    assert 0.5e6 <= parameter_count(net) <= 2e6
    assert net(torch.zeros(1, 5, 50, 70)).shape == (1, 19, 50, 70)


def test_deterministic_on_cpu(shards, tmp_path):
    config = TrainConfig(**TINY, epochs=1)
    a = train([shards], tmp_path / "a", config).record["history"][0]["loss"]
    b = train([shards], tmp_path / "b", config).record["history"][0]["loss"]
    c = train([shards], tmp_path / "c", TrainConfig(**{**TINY, "seed": 1}, epochs=1)).record
    assert a == b != c["history"][0]["loss"]
    assert Path(tmp_path / "a" / "checkpoint.pt").is_file()


def test_fraction_takes_whole_rounds():
    from training.shards import fraction_indices

    keys = [f"s__round-{r:03d}__view-{v:02d}" for r in range(10) for v in range(5)]
    idx = fraction_indices(keys, 0.1, seed=0)
    assert len(idx) == 5 and len({keys[i].rsplit("__", 1)[0] for i in idx}) == 1
    assert list(idx) == sorted(idx)
    assert len(fraction_indices(keys, 0.25, seed=0)) == 15  # at least the share: 3 rounds
    assert not np.array_equal(fraction_indices(keys, 0.1, 0), fraction_indices(keys, 0.1, 1))
    assert list(fraction_indices(keys, 1.0, 0)) == list(range(50))
