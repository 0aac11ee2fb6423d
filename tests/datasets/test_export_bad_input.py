"""Exporters on bad input: one line naming the file or cause; --skip-bad goes on and lists
what it skipped; a shard is written completely or not at all (also when the process dies)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import h5py
import pytest
from typer.testing import CliRunner

from benchmarks.export import write_synthetic_session
from datasets.errors import SessionError
from datasets.exporters import ExportOptions, export
from datasets.session import Session
from robolabel import app

ROOT = Path(__file__).resolve().parents[2]
FORMATS = ["hdf5", "webdataset", "bop", "coco"]
# CLI arguments of every export variant: hdf5 in both layouts.
VARIANTS = {
    "hdf5": ["--format", "hdf5"],  # the default layout, png
    "hdf5-array": ["--format", "hdf5", "--hdf5-layout", "array"],
    "webdataset": ["--format", "webdataset"],
    "bop": ["--format", "bop"],
    "coco": ["--format", "coco"],
}
LAYOUTS = ["png", "array"]


def one_line(result) -> str:
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    return lines[0]


@pytest.fixture
def damaged(tmp_path) -> dict[str, Path]:
    """A labeled session with a truncated color PNG, a missing depth file, a corrupt
    label.json and a truncated mask, and a second session with no labels run."""
    s = write_synthetic_session(tmp_path / "sessions" / "good", rounds=3, views=3)
    files = {}
    files["color"] = s / "rounds/round-000/view-01/color.png"
    files["color"].write_bytes(files["color"].read_bytes()[:200])
    files["depth"] = s / "rounds/round-001/view-00/depth.png"
    files["depth"].unlink()
    files["label"] = s / "labels/run-a/round-001/view-02/label.json"
    files["label"].write_text('{"accepted": tr')
    files["mask"] = s / "labels/run-a/round-002/view-01/mask.png"
    files["mask"].write_bytes(files["mask"].read_bytes()[:60])
    unlabeled = write_synthetic_session(tmp_path / "sessions" / "nolabels", rounds=1, views=2)
    for p in sorted((unlabeled / "labels").rglob("*"), reverse=True):
        p.unlink() if p.is_file() else p.rmdir()
    (unlabeled / "labels").rmdir()
    return {"session": s, "unlabeled": unlabeled, **files}


@pytest.mark.parametrize("variant", VARIANTS)
def test_truncated_png_stops_with_one_line_naming_it(damaged, tmp_path, variant):
    r = CliRunner().invoke(
        app, ["export", str(damaged["session"]), *VARIANTS[variant], "--out", str(tmp_path / "o")]
    )
    assert r.exit_code == 1
    line = one_line(r)
    assert line.startswith("error: ") and "Traceback" not in r.output
    assert str(damaged["color"]) in line and "not a readable PNG (truncated or corrupt)" in line
    # Nothing half-written is left: no temporary shard, no index.
    assert not (tmp_path / "o" / "index.json").exists()
    assert not [p for p in (tmp_path / "o").rglob("*") if ".tmp-" in p.name]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_each_bad_input_names_its_file(damaged, tmp_path, layout):
    s = damaged["session"]
    cases = {
        "depth": (s, f"{damaged['depth']}: file is missing"),
        "label": (s, f"{damaged['label']}: not valid JSON"),
        "mask": (s, f"{damaged['mask']}: not a readable PNG"),
    }
    for what, (session, message) in cases.items():
        # Repair the others so that this one is hit first.
        work = tmp_path / what
        subprocess.run(["cp", "-r", str(session), str(work)], check=True)
        for other in ("color", "depth", "label", "mask"):
            if other != what:
                rel = damaged[other].relative_to(s)
                _restore(work, rel)
        r = CliRunner().invoke(
            app,
            ["export", str(work), "--format", "hdf5", "--hdf5-layout", layout, "--out",
             str(tmp_path / f"o-{what}")],
        )  # fmt: skip
        assert r.exit_code == 1, r.output
        assert message.replace(str(s), str(work)) in one_line(r)


def _restore(session: Path, rel: Path) -> None:
    """Stand-in for a repair: drop the bad frame from the labels run (or, for a capture
    file, its label) so the export no longer reads it."""
    parts = rel.parts
    if parts[0] == "labels":
        label_dir = session / Path(*parts[:-1])
    else:  # rounds/round-NNN/view-XX/file.png
        label_dir = session / "labels" / "run-a" / parts[1] / parts[2]
    for p in label_dir.iterdir():
        p.unlink()
    label_dir.rmdir()


def test_session_without_labels_run(damaged, tmp_path):
    r = CliRunner().invoke(
        app, ["export", str(damaged["unlabeled"]), "--format", "coco", "--out", str(tmp_path / "o")]
    )
    assert r.exit_code == 1
    assert one_line(r) == (
        f"error: no labels run in {damaged['unlabeled']}; run `robolabel label {damaged['unlabeled']}` first"
    )
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("variant", VARIANTS)
def test_skip_bad_goes_on_and_lists_what_it_skipped(damaged, tmp_path, variant):
    out = tmp_path / "o"
    r = CliRunner().invoke(
        app,
        [
            "export",
            str(damaged["session"].parent),
            *VARIANTS[variant],
            "--out",
            str(out),
            "--skip-bad",
            "--shard-size",
            "2",
        ],
    )
    assert r.exit_code == 0, r.output
    index = json.loads((out / "index.json").read_text())
    skipped = {s["what"]: s["reason"] for s in index["skipped"]}
    assert len(skipped) == 5
    assert str(damaged["unlabeled"]) in skipped
    assert "no labels run" in skipped[str(damaged["unlabeled"])]
    reasons = " | ".join(skipped.values())
    for key in ("color", "depth", "label", "mask"):
        assert str(damaged[key]) in reasons
    assert "skipped 5 bad input(s):" in r.output
    for what in skipped:
        assert what in r.output
    assert sum(i["frames"] for i in index["splits"].values()) == 9 - 4


@pytest.mark.parametrize("layout", LAYOUTS)
def test_atomic_shard_on_error(tmp_path, layout):
    """The 5th frame is bad, shards hold 3: shard 0 is complete, shard 1 never appears."""
    s = write_synthetic_session(tmp_path / "s", rounds=3, views=3)
    bad = Session.open(s).captures("round-001")[1]
    p = s / bad.files["color"]
    p.write_bytes(p.read_bytes()[:-30])
    out = tmp_path / "o"
    with pytest.raises(SessionError, match="truncated"):
        export([s], "hdf5", out, ExportOptions(shard_size=3, format_options={"layout": layout}))
    assert sorted(p.name for p in (out / "train").iterdir()) == ["shard-000000.h5"]
    with h5py.File(out / "train" / "shard-000000.h5") as f:
        assert f.attrs["frames"] == 3 and f["rgb"].shape[0] == 3
    assert not _write_ahead_threads(), "the export's disk thread outlived the failed export"


def _write_ahead_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "write-ahead"]


def test_the_write_ahead_thread_ends_with_the_export(tmp_path, monkeypatch):
    """The thread that writes dirty pages back while an export runs (datasets.atomic.
    write_ahead) runs during the export, and is gone when it returns or fails."""
    import datasets.exporters.base as base

    seen = []
    real_mask = base.Sample.mask

    def mask(self):
        seen.append(len(_write_ahead_threads()))
        return real_mask(self)

    monkeypatch.setattr(base.Sample, "mask", mask)
    s = write_synthetic_session(tmp_path / "s", rounds=2, views=2)
    export([s], "webdataset", tmp_path / "o", ExportOptions(shard_size=1))
    assert seen and all(n == 1 for n in seen)
    assert not _write_ahead_threads()


@pytest.mark.parametrize("variant", ["hdf5", "hdf5-array", "webdataset", "coco"])
def test_atomic_shard_when_the_process_dies(tmp_path, variant):
    """Kill the exporting process (os._exit, no cleanup) in the middle of its 3rd shard:
    every shard under a final name is complete; the torn one exists only as a temp name."""
    fmt = variant.split("-")[0]
    fo = {"layout": "array"} if variant == "hdf5-array" else {}
    s = write_synthetic_session(tmp_path / "s", rounds=3, views=3)
    out = tmp_path / "o"
    script = textwrap.dedent(
        f"""
        import os
        from pathlib import Path
        from datasets.exporters import ExportOptions, export, get_exporter
        cls = get_exporter({fmt!r})
        real = cls.write
        count = [0]
        def dying_write(self, prepared):
            count[0] += 1
            if count[0] == 6:
                os._exit(9)
            real(self, prepared)
        cls.write = dying_write
        options = ExportOptions(shard_size=2, format_options={fo!r})
        export([Path({str(s)!r})], {fmt!r}, Path({str(out)!r}), options)
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}
    )
    assert proc.returncode == 9
    assert not (out / "index.json").exists()
    names = sorted(p.name for p in (out / "train").iterdir())
    final = [n for n in names if not n.startswith(".")]
    assert len(final) == 2 and all(n.startswith("shard-00000") for n in final)
    assert any(".tmp-" in n for n in names)  # the torn third shard, never renamed
    if fmt == "hdf5":
        for n in final:
            with h5py.File(out / "train" / n) as f:
                assert f.attrs["frames"] == 2 and f.attrs["layout"] == (fo.get("layout") or "png")
                assert all(f[k].shape[0] == 2 for k in ("rgb", "depth", "mask", "confidence"))
    elif fmt == "webdataset":
        import tarfile

        for n in final:
            with tarfile.open(out / "train" / n) as t:
                assert len(t.getnames()) == 2 * 5
    else:
        for n in final:
            doc = json.loads((out / "train" / n / "annotations.json").read_text())
            assert len(doc["images"]) == 2


def test_png_layout_catches_a_corrupt_mask_it_does_not_decode(tmp_path):
    """The png layout passes the labeler's mask through undecoded: a flipped byte inside it
    (size and trailer intact) is caught by the PNG chunk CRCs, naming the file."""
    s = write_synthetic_session(tmp_path / "s", rounds=1, views=2)
    mask = s / "labels/run-a/round-000/view-01/mask.png"
    data = bytearray(mask.read_bytes())
    data[len(data) // 2] ^= 0x55
    mask.write_bytes(bytes(data))
    with pytest.raises(SessionError, match=f"{mask}: not a readable PNG .*CRC"):
        export([s], "hdf5", tmp_path / "o", ExportOptions())
    r = export([s], "hdf5", tmp_path / "o2", ExportOptions(skip_bad=True))
    assert r.frames == 1 and str(mask) in r.skipped[0]["reason"]


def _record_syncs(monkeypatch, syncfs: bool) -> list[tuple[str, str, str]]:
    """Record every rename ("rename", src, dst) and sync ("sync", path or ALL, "") the
    export makes, in order; the write-ahead thread is off (the promise needs no help)."""
    import contextlib

    import datasets.atomic as atomic
    import datasets.exporters.base as base

    monkeypatch.setattr(base, "write_ahead", lambda out: contextlib.nullcontext())
    ops: list[tuple[str, str, str]] = []
    real_replace, real_fsync, real_syncfs = os.replace, os.fsync, atomic._syncfs()

    def replace(src, dst):
        real_replace(src, dst)
        ops.append(("rename", str(src), str(dst)))

    def fsync(fd):
        real_fsync(fd)
        ops.append(("sync", os.readlink(f"/proc/self/fd/{fd}"), ""))

    def recording_syncfs():
        if not syncfs or real_syncfs is None:
            return None
        return lambda fd: (ops.append(("sync", "ALL", "")), real_syncfs(fd))[1]

    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(atomic, "_syncfs", recording_syncfs)
    return ops


@pytest.mark.parametrize("syncfs", [True, False], ids=["syncfs", "fsync-each"])
@pytest.mark.parametrize("fmt", FORMATS)
def test_shards_are_renamed_after_a_sync_and_the_index_after_every_rename(
    tmp_path, monkeypatch, fmt, syncfs
):
    """What a power loss may keep: a shard under its final name only once its files were
    synced (with the per-file fallback: each of them), and index.json only once every
    shard's rename was synced. The write-ahead thread is off: the promise needs no help."""
    ops = _record_syncs(monkeypatch, syncfs)
    s = write_synthetic_session(tmp_path / "s", rounds=3, views=2)
    out = tmp_path / "o"
    export([s], fmt, out, ExportOptions(shard_size=2))

    split = str(out / "train")
    renames = [i for i, op in enumerate(ops) if op[0] == "rename"]
    shards = [i for i in renames if str(Path(ops[i][2]).parent) == split]
    assert len(shards) == 3, ops
    for prev, i in zip([-1, *shards], shards, strict=False):
        synced = {p for kind, p, _ in ops[prev + 1 : i] if kind == "sync"}
        if "ALL" in synced:
            continue
        tmp, final = Path(ops[i][1]), Path(ops[i][2])
        # the shard has moved on: its files, by their names under the temporary folder
        want = [tmp] + (
            [tmp / f.relative_to(final) for f in final.rglob("*")] if final.is_dir() else []
        )
        missing = [str(w) for w in want if str(w) not in synced]
        assert not missing, f"{ops[i][2]} renamed before {missing[:3]} were synced"
    index = max(i for i in renames if ops[i][2] == str(out / "index.json"))
    after = {p for kind, p, _ in ops[shards[-1] + 1 : index] if kind == "sync"}
    assert "ALL" in after or split in after, (
        "index.json renamed before the shard renames were synced"
    )


def test_bop_scenes_share_a_sync_until_they_hold_shard_size_frames(tmp_path, monkeypatch):
    """BOP writes one scene per round (2 frames here). With --shard-size 4 the first two
    scenes are renamed after one sync together, the third at the export's end: a sync per
    group of scenes, not per scene, and never a rename before its files' sync."""
    ops = _record_syncs(monkeypatch, syncfs=True)
    s = write_synthetic_session(tmp_path / "s", rounds=3, views=2)
    out = tmp_path / "o"
    export([s], "bop", out, ExportOptions(shard_size=4))
    split = str(out / "train")
    seen = [
        "sync" if op[0] == "sync" else Path(op[2]).name
        for op in ops
        if op == ("sync", "ALL", "") or (op[0] == "rename" and str(Path(op[2]).parent) == split)
    ]
    assert seen == ["sync", "000000", "000001", "sync", "000002", "sync"], ops
    assert sorted(p.name for p in (out / "train").iterdir()) == ["000000", "000001", "000002"]
