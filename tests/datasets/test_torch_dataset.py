"""The torch Dataset over HDF5 shards; and that the module imports without torch."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.export import write_synthetic_session
from datasets.errors import SessionError
from datasets.exporters import ExportOptions, export
from datasets.session import Session
from tests.datasets.export_readers import read_hdf5

torch = pytest.importorskip("torch")  # an optional dependency of this module only

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module", params=["png", "array"])
def shards(tmp_path_factory, request) -> Path:
    root = tmp_path_factory.mktemp(f"torch-{request.param}")
    s = write_synthetic_session(root / "s", rounds=4, views=3)
    out = root / "out"
    options = ExportOptions(
        split={"train": 0.75, "val": 0.25}, shard_size=4, format_options={"layout": request.param}
    )
    export([s], "hdf5", out, options)
    return out


def test_items_match_the_shards(shards):
    from datasets.torch_dataset import H5FrameDataset

    ds = H5FrameDataset(shards, "train")
    plain = read_hdf5(shards)
    assert len(ds) == 9 == sum(1 for g in plain.values() if g["split"] == "train")
    session = Session.open(shards.parent / "s")
    for i in range(len(ds)):
        item = ds[i]
        g = plain[item["key"]]
        # ... and the session's own pixels (the plain reader could share a decoding mistake)
        _, pass_name, view = item["key"].split("__")
        frame = session.read_frame(session.get(pass_name, int(view[5:])))
        np.testing.assert_array_equal(item["rgb"].permute(1, 2, 0).numpy(), frame.color)
        np.testing.assert_allclose(item["depth"][0].numpy(), frame.depth, atol=1e-6)
        assert item["rgb"].shape == (3, 48, 64) and item["rgb"].dtype == torch.uint8
        np.testing.assert_array_equal(item["rgb"].permute(1, 2, 0).numpy(), g["rgb"])
        assert item["depth"].shape == (1, 48, 64) and item["depth"].dtype == torch.float32
        np.testing.assert_allclose(item["depth"][0].numpy(), g["depth_m"], atol=1e-6)
        np.testing.assert_array_equal(item["mask"].numpy(), g["mask"])
        np.testing.assert_allclose(item["confidence"].numpy(), g["confidence"] / 255.0, atol=1e-6)
        np.testing.assert_allclose(item["K"].numpy(), g["K"], atol=1e-5)
        np.testing.assert_array_equal(item["T_world_camera"].numpy(), g["T_world_camera"])
        assert item["object_names"] == g["names"] == ["box", "bottle"]
        assert item["quality"] == pytest.approx(0.9)
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_dataloader_with_workers(shards):
    from datasets.torch_dataset import H5FrameDataset, collate

    ds = H5FrameDataset(shards, "val")
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate)
    keys = []
    for batch in loader:
        assert batch["rgb"].dtype == torch.uint8 and batch["rgb"].shape[1:] == (3, 48, 64)
        assert batch["depth"].shape[1:] == (1, 48, 64)
        assert batch["quality"].shape == (len(batch["key"]),)
        keys += batch["key"]
    assert len(keys) == len(set(keys)) == 3


def test_bad_root_and_split(shards, tmp_path):
    from datasets.torch_dataset import H5FrameDataset

    with pytest.raises(SessionError, match="no index.json"):
        H5FrameDataset(tmp_path)
    with pytest.raises(SessionError, match="no split 'test' \\(splits: train, val\\)"):
        H5FrameDataset(shards, "test")


def test_corrupt_png_entry_names_the_shard(tmp_path):
    import h5py

    from datasets.torch_dataset import H5FrameDataset

    s = write_synthetic_session(tmp_path / "s", rounds=1, views=2)
    export([s], "hdf5", tmp_path / "o", ExportOptions())
    shard = tmp_path / "o" / "train" / "shard-000000.h5"
    with h5py.File(shard, "r+") as f:
        f["mask"][1] = np.zeros(40, np.uint8)
    ds = H5FrameDataset(tmp_path / "o")
    assert ds[0]["mask"].shape == (48, 64)
    with pytest.raises(SessionError, match=f"{shard}: mask\\[1\\] is not a readable PNG"):
        ds[1]


def test_module_imports_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None\n"  # makes `import torch` raise ImportError
        "import datasets.torch_dataset as m\n"
        "assert m.torch is None\n"
        "try:\n    m.H5FrameDataset('x')\nexcept Exception as e:\n    print(type(e).__name__, e)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("SessionError H5FrameDataset needs PyTorch")
