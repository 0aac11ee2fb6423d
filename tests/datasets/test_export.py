"""Exporters: import -> session -> export -> read back for every format, splits by round,
--min-quality, --shard-size, the index, the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from benchmarks.export import write_labels_run, write_synthetic_session
from datasets.errors import SessionError
from datasets.exporters import ExportOptions, export, exporter_names, parse_split
from datasets.importers import import_archive
from datasets.importers.apc2016 import decode_apc_depth, parse_cam_info
from datasets.labels import open_run
from datasets.session import Session
from robolabel import app
from tests.datasets.export_readers import READERS

FORMATS = ["hdf5", "webdataset", "bop", "coco"]
# Every export variant a round trip covers: (format, format_options); hdf5 in both layouts.
EXPORTS = {
    "hdf5": ("hdf5", {}),  # the default layout, png
    "hdf5-array": ("hdf5", {"layout": "array"}),
    "hdf5-array-gzip": ("hdf5", {"layout": "array", "rgb_compression": "gzip"}),
    "webdataset": ("webdataset", {}),
    "bop": ("bop", {}),
    "coco": ("coco", {}),
}
APC = Path(__file__).resolve().parents[1] / "data" / "apc2016" / "scene-0000"


def expected_frames(session_path: Path, run: str | None = None, min_quality: float | None = None):
    """What an export of a session must contain: its accepted frames, from the session."""
    s = Session.open(session_path)
    out = {}
    for lf in open_run(s, run).frames(accepted=True, min_quality=min_quality):
        frame = lf.read_frame()
        out[f"{session_path.name}__{lf.pass_name}__view-{lf.view:02d}"] = {
            "rgb": frame.color,
            "depth_m": frame.depth,
            "mask": lf.mask(),
            "K": s.intrinsics.K,
            "T_world_camera": lf.capture.T_world_camera,
            "names": [o["name"] for o in s.round_info(lf.pass_name)["objects"]],
            "depth_scale": s.depth_scale,
        }
    return out


def assert_same(got: dict, want: dict, fmt: str) -> None:
    assert sorted(got) == sorted(want)
    for key, w in want.items():
        g = got[key]
        np.testing.assert_array_equal(g["rgb"], w["rgb"], err_msg=f"{fmt} {key} rgb")
        np.testing.assert_allclose(
            g["depth_m"], w["depth_m"], atol=w["depth_scale"] / 2, err_msg=f"{fmt} {key} depth"
        )
        np.testing.assert_array_equal(g["mask"], w["mask"], err_msg=f"{fmt} {key} mask")
        np.testing.assert_allclose(g["K"], w["K"], atol=1e-9)
        np.testing.assert_allclose(g["T_world_camera"], w["T_world_camera"], atol=1e-9)
        if fmt == "coco":  # COCO has annotations only for objects with pixels
            present = {v: n for v, n in enumerate(w["names"], start=1) if (w["mask"] == v).any()}
            assert g["names_by_value"] == present
        else:
            assert g["names"] == w["names"]


@pytest.fixture(scope="module")
def labeled(tmp_path_factory) -> Path:
    """4 rounds x 3 views, qualities 0.50..0.95, one rejected frame."""
    path = tmp_path_factory.mktemp("labeled") / "sess"
    return write_synthetic_session(
        path,
        rounds=4,
        views=3,
        quality=lambda p, v: 0.5 + 0.1 * v + 0.05 * int(p[-1]),
        rejected={("round-001", 2)},
    )


def test_registry_lists_formats():
    assert exporter_names() == ["bop", "coco", "hdf5", "webdataset"]
    with pytest.raises(
        SessionError,
        match="unknown export format 'tfrecord'; known formats: bop, coco, hdf5, webdataset",
    ):
        export([Path("x")], "tfrecord", Path("y"))


@pytest.mark.parametrize("variant", EXPORTS)
def test_round_trip_synthetic(labeled, tmp_path, variant):
    fmt, fo = EXPORTS[variant]
    result = export([labeled], fmt, tmp_path / fmt, ExportOptions(shard_size=4, format_options=fo))
    want = expected_frames(labeled)
    assert len(want) == 11  # 12 frames, one rejected
    assert result.frames == 11
    assert result.index["filtered"] == {"rejected": 1, "below_min_quality": 0, "unlabeled": 0}
    got = READERS[fmt](tmp_path / fmt)
    assert_same(got, want, fmt)
    if fmt == "hdf5":
        assert {g["layout"] for g in got.values()} == {fo.get("layout", "png")}
        for key, g in got.items():  # the labels run's confidence maps, pixel for pixel
            session, pass_name, view = key.split("__")
            conf = cv2.imread(
                str(labeled / "labels/run-a" / pass_name / view / "confidence.png"), 0
            )
            np.testing.assert_array_equal(g["confidence"], conf)


def make_images_folder(root: Path, rng) -> dict:
    """A user's rig folder: 3 frames of 64x48 color/depth (mm) + camera.json + poses.json."""
    w, h = 64, 48
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    K = [[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]]
    (root / "camera.json").write_text(
        json.dumps(
            {"width": w, "height": h, "K": K, "depth_scale": 0.001, "objects": ["mug", "book"]}
        )
    )
    src = {"K": np.array(K), "frames": {}}
    poses = {}
    for i, name in enumerate(["a", "b", "c"]):
        color = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        depth_mm = rng.integers(300, 1500, (h, w)).astype(np.uint16)
        depth_mm[:3] = 0
        cv2.imwrite(str(root / "color" / f"{name}.png"), cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth" / f"{name}.png"), depth_mm)
        T = np.eye(4)
        T[:3, 3] = [0.1 * i, -0.2, 0.4 + 0.01 * i]
        T[:3, :3] = cv2.Rodrigues(np.array([0.1 * i, 0.2, -0.1]))[0]
        poses[name] = T.tolist()
        src["frames"][i] = {"rgb": color, "depth_m": depth_mm * 0.001, "T": T}
    (root / "poses.json").write_text(json.dumps(poses))
    return src


@pytest.mark.parametrize("variant", EXPORTS)
def test_round_trip_from_imported_images(tmp_path, variant):
    """import -> session -> export -> read back gives the source's pixels, depth (to the
    session's 0.1 mm), intrinsics and poses, and the labels' masks."""
    src = make_images_folder(tmp_path / "rig", np.random.default_rng(3))
    session_path = import_archive("images", tmp_path / "rig", tmp_path / "rig-session")
    s = Session.open(session_path)
    masks = {}
    for v in range(3):
        m = np.zeros((48, 64), np.uint8)
        m[5 + v : 20, 10:30] = 1
        m[25:40, 35 + v : 60] = 2
        masks[("round-000", v)] = m
    write_labels_run(s, masks)
    fmt, fo = EXPORTS[variant]
    export([session_path], fmt, tmp_path / "out", ExportOptions(format_options=fo))
    got = READERS[fmt](tmp_path / "out")
    assert len(got) == 3
    for v in range(3):
        g = got[f"rig-session__round-000__view-{v:02d}"]
        f = src["frames"][v]
        np.testing.assert_array_equal(g["rgb"], f["rgb"])
        np.testing.assert_allclose(g["depth_m"], f["depth_m"], atol=0.00005)
        np.testing.assert_array_equal(g["mask"], masks[("round-000", v)])
        np.testing.assert_allclose(g["K"], src["K"], atol=1e-9)
        np.testing.assert_allclose(g["T_world_camera"], f["T"], atol=1e-9)


@pytest.fixture(scope="module")
def apc_labeled(tmp_path_factory) -> Path:
    """Three real APC frames imported, labeled with the sample's segm/ masks (values
    renumbered 1..n) as a stand-in for the labeler."""
    root = tmp_path_factory.mktemp("apc")
    scene = root / "scene-0000"
    scene.mkdir()
    shutil.copy(APC / "cam.info.txt", scene)
    for f in (0, 7, 14):
        for kind in ("color", "depth"):
            shutil.copy(APC / f"frame-{f:06d}.{kind}.png", scene)
    s = Session.open(import_archive("apc2016", scene, root / "apc"))
    masks = {}
    for view, f in enumerate((0, 7, 14)):
        segm = cv2.imread(str(APC / "segm" / f"frame-{f:06d}.segm.png"), cv2.IMREAD_UNCHANGED)
        m = np.zeros_like(segm)
        for k, value in enumerate(sorted(set(np.unique(segm)) - {0}), start=1):
            m[segm == value] = k
        masks[("round-000", view)] = m
    write_labels_run(s, masks)
    return s.path


@pytest.mark.parametrize("variant", EXPORTS)
def test_round_trip_real_apc_frames(apc_labeled, tmp_path, variant):
    fmt, fo = EXPORTS[variant]
    export([apc_labeled], fmt, tmp_path / "out", ExportOptions(format_options=fo))
    got = READERS[fmt](tmp_path / "out")
    info = parse_cam_info(APC / "cam.info.txt")
    assert len(got) == 3
    for view, f in enumerate((0, 7, 14)):
        g = got[f"apc__round-000__view-{view:02d}"]
        color = cv2.cvtColor(cv2.imread(str(APC / f"frame-{f:06d}.color.png")), cv2.COLOR_BGR2RGB)
        raw = cv2.imread(str(APC / f"frame-{f:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(g["rgb"], color)
        np.testing.assert_allclose(g["depth_m"], decode_apc_depth(raw), atol=0.00005)
        np.testing.assert_allclose(g["K"], info.K_color, atol=1e-9)
        np.testing.assert_allclose(g["T_world_camera"], info.T_world_camera[f], atol=1e-9)
        assert g["mask"].max() >= 3


def test_min_quality_and_run_selection(labeled, tmp_path):
    r = export([labeled], "hdf5", tmp_path / "q", ExportOptions(min_quality=0.7))
    want = expected_frames(labeled, min_quality=0.7)
    got = READERS["hdf5"](tmp_path / "q")
    assert sorted(got) == sorted(want)
    assert all(g["quality"] >= 0.7 for g in got.values())
    assert 0 < len(got) < 11
    assert r.index["filtered"]["below_min_quality"] == 11 - len(got)
    with pytest.raises(SessionError, match="no labels run 'nope'"):
        export([labeled], "hdf5", tmp_path / "q2", ExportOptions(run="nope"))


def test_split_by_round_is_deterministic_and_leak_free(tmp_path):
    a = write_synthetic_session(tmp_path / "a", rounds=6, views=2, seed=1)
    b = write_synthetic_session(tmp_path / "b", rounds=4, views=2, seed=2)
    options = ExportOptions(split=parse_split("train=0.9,val=0.1"), shard_size=3)
    r1 = export([a, b], "webdataset", tmp_path / "o1", options)
    r2 = export([b, a], "webdataset", tmp_path / "o2", options)
    s1, s2 = r1.index["splits"], r2.index["splits"]
    assert {k: v["rounds"] for k, v in s1.items()} == {k: v["rounds"] for k, v in s2.items()}
    assert (len(s1["train"]["rounds"]), len(s1["val"]["rounds"])) == (9, 1)
    assert not set(s1["train"]["rounds"]) & set(s1["val"]["rounds"])
    got = READERS["webdataset"](tmp_path / "o1")
    split_of_round: dict[str, set] = {}
    for key, g in got.items():
        session, round_, _ = key.split("__")
        split_of_round.setdefault(f"{session}/{round_}", set()).add(g["split"])
    assert len(split_of_round) == 10
    assert all(len(s) == 1 for s in split_of_round.values())  # no placement in two splits
    assert s1["val"]["frames"] == 2 and s1["train"]["frames"] == 18
    # The same bytes for the same input.
    for split in ("train", "val"):
        for x, y in zip(s1[split]["shards"], s2[split]["shards"], strict=True):
            assert (tmp_path / "o1" / x["path"]).read_bytes() == (
                tmp_path / "o2" / y["path"]
            ).read_bytes()


def test_parse_split_errors():
    assert parse_split("train=0.8,val=0.1,test=0.1") == {"train": 0.8, "val": 0.1, "test": 0.1}
    for bad, msg in (
        ("train=0.9", "sum to 1"),
        ("train:1", "NAME=FRACTION"),
        ("a=0.5,a=0.5", "twice"),
    ):
        with pytest.raises(SessionError, match=msg):
            parse_split(bad)


@pytest.mark.parametrize("layout", ["png", "array"])
def test_shard_size_and_index(labeled, tmp_path, layout):
    r = export(
        [labeled], "hdf5", tmp_path / "s",
        ExportOptions(shard_size=4, format_options={"layout": layout}),
    )  # fmt: skip
    shards = r.index["splits"]["train"]["shards"]
    assert [s["frames"] for s in shards] == [4, 4, 3]
    assert [s["path"] for s in shards] == [f"train/shard-{i:06d}.h5" for i in range(3)]
    assert {(s["layout"], s["depth_scale"]) for s in shards} == {(layout, 0.0001)}
    assert r.index["hdf5"]["layout"] == layout and r.index["hdf5"]["depth_scale"] == 0.0001
    assert r.index["objects"] == {"1": "bottle", "2": "box"}
    assert r.index["sources"][0]["run"] == "run-a"
    assert json.loads((tmp_path / "s" / "index.json").read_text()) == r.index
    import h5py

    with h5py.File(tmp_path / "s" / shards[0]["path"]) as f:
        assert f.attrs["layout"] == layout and f.attrs["schema"] == "robolabel.hdf5/2"
        assert f.attrs["depth_scale"] == 0.0001 and f.attrs["frames"] == 4
        if layout == "array":
            assert f["rgb"].chunks == (1, 48, 64, 3) and f["rgb"].compression == "lzf"
            assert f["depth"].compression == "lzf" and f["depth"].shuffle
            assert f.attrs["rgb_compression"] == "lzf"
        else:
            for name in ("rgb", "depth", "mask", "confidence"):
                assert f[name].shape == (4,)
                assert h5py.check_vlen_dtype(f[name].dtype) == np.uint8
            assert "rgb_compression" not in f.attrs
        for name in ("K", "T_world_camera", "quality", "view", "key"):
            assert f[name].chunks is not None and f[name].compression == "gzip", name
        assert f["K"].shape == (4, 3, 3) and f["T_world_camera"].shape == (4, 4, 4)
        assert list(f["object_names"].asstr()[:]) == ["background", "bottle", "box"]


def test_bop_scene_per_round(labeled, tmp_path):
    """BOP: one scene per round (and at most --shard-size frames per scene)."""
    rb = export([labeled], "bop", tmp_path / "b", ExportOptions(shard_size=2))
    scenes = rb.index["splits"]["train"]["shards"]
    assert [(s["pass"], s["frames"]) for s in scenes] == [
        ("round-000", 2), ("round-000", 1), ("round-001", 2), ("round-002", 2),
        ("round-002", 1), ("round-003", 2), ("round-003", 1),
    ]  # fmt: skip


def test_refuses_a_non_empty_out(labeled, tmp_path):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "x").write_text("x")
    with pytest.raises(SessionError, match="not empty"):
        export([labeled], "coco", tmp_path / "o")


def test_cli_export_and_import(labeled, tmp_path):
    runner = CliRunner()
    r = runner.invoke(
        app,
        ["export", str(labeled), "--format", "hdf5", "--out", str(tmp_path / "c"), "--split", "train=0.5,val=0.5",
         "--shard-size", "2", "--min-quality", "0.6"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "train: " in r.output and "val: " in r.output and "below --min-quality" in r.output
    index = json.loads((tmp_path / "c" / "index.json").read_text())
    assert index["options"]["split"] == {"train": 0.5, "val": 0.5}
    r = runner.invoke(
        app, ["export", str(labeled), "--format", "parquet", "--out", str(tmp_path / "d")]
    )
    assert r.exit_code == 1 and "unknown export format 'parquet'" in r.output
    assert "Traceback" not in r.output
    r = runner.invoke(app, ["import", "apc2016", str(APC), "--out", str(tmp_path / "apc")])
    assert r.exit_code == 0, r.output
    assert "15 object frames in 1 round(s), 0 background frames" in r.output


def test_hdf5_png_layout_stores_the_session_files_as_they_are(labeled, tmp_path):
    """The default hdf5 layout copies each frame's PNG files byte for byte: no decode, no
    re-encode (the captures were checked against their journal sha256)."""
    import h5py

    r = export([labeled], "hdf5", tmp_path / "o", ExportOptions(shard_size=5))
    assert r.index["hdf5"]["layout"] == "png" and r.index["options"]["format_options"] == {}
    s = Session.open(labeled)
    run = open_run(s)
    seen = 0
    for shard in r.index["splits"]["train"]["shards"]:
        with h5py.File(tmp_path / "o" / shard["path"]) as f:
            for i in range(f.attrs["frames"]):
                _, pass_name, view = f["key"].asstr()[i].split("__")
                capture = s.get(pass_name, int(view[5:]))
                labels = run.label_dir(capture)
                assert f["rgb"][i].tobytes() == (labeled / capture.files["color"]).read_bytes()
                assert f["depth"][i].tobytes() == (labeled / capture.files["depth"]).read_bytes()
                assert f["mask"][i].tobytes() == (labels / "mask.png").read_bytes()
                assert f["confidence"][i].tobytes() == (labels / "confidence.png").read_bytes()
                seen += 1
    assert seen == 11
    # The shards hold the PNG files plus a fixed HDF5 overhead per shard (object headers,
    # B-trees, the metadata; ~40 KB), nothing per pixel.
    png_bytes = 0
    for lf in run.frames(accepted=True):
        png_bytes += sum((labeled / lf.capture.files[k]).stat().st_size for k in ("color", "depth"))
        png_bytes += lf.mask_path.stat().st_size + lf.confidence_path.stat().st_size
    shards = r.index["splits"]["train"]["shards"]
    shard_bytes = sum(sh["bytes"] for sh in shards)
    assert png_bytes < shard_bytes < png_bytes + 64_000 * len(shards)


@pytest.mark.parametrize("layout", ["png", "array"])
def test_hdf5_without_confidence_maps(tmp_path, layout):
    """A labels run without confidence.png exports confidence 255 everywhere in both layouts."""
    s = write_synthetic_session(tmp_path / "s", rounds=1, views=2, confidence=False)
    export([s], "hdf5", tmp_path / "o", ExportOptions(format_options={"layout": layout}))
    got = READERS["hdf5"](tmp_path / "o")
    assert len(got) == 2
    for g in got.values():
        assert g["confidence"].shape == (48, 64) and g["confidence"].dtype == np.uint8
        assert (g["confidence"] == 255).all()
    assert_same(got, expected_frames(s), "hdf5")


@pytest.mark.parametrize("layout", ["png", "array"])
def test_hdf5_sessions_with_different_depth_scales(tmp_path, layout):
    """Each shard holds one depth_scale (recorded in its attrs and index record); the index
    says there are several. Depth reads back in meters either way."""
    a = write_synthetic_session(tmp_path / "in" / "a", rounds=1, views=2, seed=1)
    b = write_synthetic_session(tmp_path / "in" / "b", rounds=1, views=2, seed=2)
    meta = json.loads((b / "session.json").read_text())
    meta["camera"]["depth_scale"] = 0.0002  # same units on disk, twice the meters
    (b / "session.json").write_text(json.dumps(meta))
    r = export(
        [tmp_path / "in"], "hdf5", tmp_path / "o",
        ExportOptions(shard_size=100, format_options={"layout": layout}),
    )  # fmt: skip
    shards = r.index["splits"]["train"]["shards"]
    assert [(s["frames"], s["depth_scale"]) for s in shards] == [(2, 0.0001), (2, 0.0002)]
    assert r.index["hdf5"]["depth_scale"] is None
    assert r.index["hdf5"]["depth_scales"] == [0.0001, 0.0002]
    want = {**expected_frames(a), **expected_frames(b)}
    assert_same(READERS["hdf5"](tmp_path / "o"), want, "hdf5")


def test_hdf5_layout_options(labeled, tmp_path):
    runner = CliRunner()
    r = runner.invoke(
        app,
        ["export", str(labeled), "--format", "hdf5", "--out", str(tmp_path / "a"), "--hdf5-layout", "array",
         "--rgb-compression", "none"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    index = json.loads((tmp_path / "a" / "index.json").read_text())
    assert index["options"]["format_options"] == {"layout": "array", "rgb_compression": "none"}
    import h5py

    with h5py.File(tmp_path / "a" / index["splits"]["train"]["shards"][0]["path"]) as f:
        assert f.attrs["layout"] == "array" and f.attrs["rgb_compression"] == "none"
        assert f["rgb"].compression is None and f["rgb"].shape == (11, 48, 64, 3)
    for args, message in (
        (["--rgb-compression", "gzip"], "--rgb-compression gzip applies to --hdf5-layout array"),
        (["--hdf5-layout", "tiff"], "--hdf5-layout must be one of png, array, got 'tiff'"),
        (["--hdf5-layout", "array", "--rgb-compression", "zstd"], "must be one of lzf, gzip, none"),
    ):
        out = tmp_path / "x"
        r = runner.invoke(
            app, ["export", str(labeled), "--format", "hdf5", "--out", str(out), *args]
        )
        assert r.exit_code == 1, r.output
        lines = [line for line in r.output.splitlines() if line.strip()]
        assert len(lines) == 1 and message in lines[0], r.output
        assert not (out / "index.json").exists()
        assert not [p for p in out.rglob("*") if p.is_file()]
    with pytest.raises(SessionError, match="unknown format option"):
        export([labeled], "hdf5", tmp_path / "y", ExportOptions(format_options={"level": 3}))
