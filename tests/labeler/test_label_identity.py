"""The relabel hot path writes the labels the plain path computes, bit for bit.

The fast path (a relabel worker's label_batch: PNGs decoded by imagecodecs, labels encoded
as RLE PNGs and made durable per batch) against the plain one (OpenCV decoding the inputs,
label_frame's arrays in memory): every mask and confidence map must be identical, and
label.json must carry label_frame's verdict. On a simulated session, and (slow) on the
real APC 2016 scene with its pre-scanned bin model.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import datasets.png as png_codec
from datasets.importers.apc2016 import import_apc2016
from datasets.png import read_png
from datasets.session import Session
from labeler.config import LabelerConfig, config_hash
from labeler.label import label_frame
from labeler.run import _placed
from labeler.session_backgrounds import SessionBackgrounds

APC = Path(__file__).resolve().parents[1] / "data" / "apc2016"


def _relabel_in_process(path: Path, cfg: LabelerConfig, run: str) -> None:
    from labeler.batch.tasks import Batch, SessionJob, label_batch, prepare_session

    job = SessionJob(str(path), run, cfg.to_dict(), config_hash(cfg))
    todo = prepare_session(job).todo
    for i in range(0, len(todo), 4):  # batches of 4: several commits
        label_batch(Batch(job, tuple(tuple(k) for k in todo[i : i + 4])))  # type: ignore[arg-type]


def _assert_identical(path: Path, cfg: LabelerConfig, monkeypatch) -> int:
    _relabel_in_process(path, cfg, "fast")
    monkeypatch.setattr(png_codec, "_decode_fast", lambda data, expect: None)  # OpenCV only
    s = Session.open(path)
    bgs = SessionBackgrounds(s, cfg)
    n = 0
    for c in s.object_captures():
        frame = s.read_frame(c)
        want = label_frame(frame, bgs.frame(c.view, c.T_world_camera), bgs.model(c.view), cfg,
                           objects=_placed(s, c))  # fmt: skip
        folder = s.label_dir("fast", c)
        doc = json.loads((folder / "label.json").read_text())
        assert (doc["accepted"], doc["quality"], doc["reason"]) == (
            want.accepted, float(want.quality), want.reason,
        )  # fmt: skip
        for name, arr in (("mask", want.mask), ("confidence", want.confidence)):
            if arr is None:
                assert not (folder / f"{name}.png").exists()
                continue
            got = read_png(folder / f"{name}.png", "mask")
            assert got.dtype == arr.dtype and np.array_equal(got, arr), f"{folder}/{name}.png"
            n += 1
    return n


def test_relabel_labels_equal_label_frame_on_a_sim_session(sim_session, monkeypatch):
    assert _assert_identical(sim_session, LabelerConfig(), monkeypatch) >= 10


@pytest.mark.slow
def test_relabel_labels_equal_label_frame_on_the_apc_scene(tmp_path, monkeypatch):
    path = import_apc2016(APC / "scene-0000", tmp_path / "apc")
    cfg = LabelerConfig(model_file=str(APC / "models" / "bins" / "binB.ply"))
    assert _assert_identical(path, cfg, monkeypatch) >= 15
