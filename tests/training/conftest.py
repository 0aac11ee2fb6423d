"""Tiny exports to train on: synthetic sessions (64x48, boxes in front of a slanted wall)."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.export import write_synthetic_session
from datasets.exporters import ExportOptions, export

pytest.importorskip("torch")


def make_export(
    root: Path, objects=("box", "bottle"), rounds=4, views=3, seed=0, **options
) -> Path:
    session = write_synthetic_session(root / "session", rounds=rounds, views=views,
                                      objects=objects, seed=seed)  # fmt: skip
    return export([session], "hdf5", root / "shards", ExportOptions(**options)).out


@pytest.fixture(scope="session")
def shards(tmp_path_factory) -> Path:
    """12 frames (4 rounds x 3 views), objects box and bottle, one split "train"."""
    return make_export(tmp_path_factory.mktemp("tiny"))


@pytest.fixture(scope="session")
def other_shards(tmp_path_factory) -> Path:
    """The same kind of export, of other objects (box and can)."""
    return make_export(tmp_path_factory.mktemp("other"), objects=("box", "can"), seed=1)
