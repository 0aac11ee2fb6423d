"""A visible label.json means its PNGs survive a power loss, with labels made durable per batch.

The batch relabeler stages a batch's labels in a DurableGroup and commits them together. A
power loss may keep any subset of the operations that were not synced yet, so the promise
holds when, for every label.json renamed into place, the PNGs of its folder were written,
synced, renamed into place and synced again before that rename, and label.json's own data
was synced before it. The operations of a real `label_batch` (its writes, renames and
syncs) are recorded and checked against that rule, with syncfs and with the per-file fsync
fallback; the checker itself is shown to catch a wrong order.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import datasets.atomic as atomic
from datasets.atomic import DurableGroup
from datasets.session import Session
from labeler.config import LabelerConfig, config_hash

ALL = "ALL"  # a sync of the whole filesystem


class OpLog:
    """Writes, renames, removals and syncs, in order, as (kind, path, path-or-None)."""

    def __init__(self, monkeypatch, syncfs: bool):
        self.ops: list[tuple[str, str, str | None]] = []
        real_write, real_replace, real_unlink, real_fsync = (
            atomic._write, os.replace, os.unlink, os.fsync,
        )  # fmt: skip

        def write(f, data):
            self.ops.append(("write", str(f.name), None))
            return real_write(f, data)

        def replace(src, dst):
            real_replace(src, dst)
            self.ops.append(("rename", str(src), str(dst)))

        def unlink(path, *a, **k):
            real_unlink(path, *a, **k)
            self.ops.append(("unlink", str(path), None))

        def fsync(fd):
            real_fsync(fd)
            self.ops.append(("sync", os.readlink(f"/proc/self/fd/{fd}"), None))

        monkeypatch.setattr(atomic, "_write", write)
        monkeypatch.setattr(os, "replace", replace)
        monkeypatch.setattr(os, "unlink", unlink)
        monkeypatch.setattr(os, "fsync", fsync)
        real_syncfs = atomic._syncfs()

        def recording_syncfs():
            if not syncfs or real_syncfs is None:
                return None

            def call(fd):
                rc = real_syncfs(fd)
                self.ops.append(("sync", ALL, None))
                return rc

            return call

        monkeypatch.setattr(atomic, "_syncfs", recording_syncfs)


def _synced_between(ops, lo: int, hi: int, path: str) -> bool:
    return any(kind == "sync" and p in (ALL, path) for kind, p, _ in ops[lo + 1 : hi])


def power_loss_violations(ops) -> list[str]:
    """What a power loss could break: for each label.json rename, a PNG of its folder or
    label.json's own data that is not durable at that moment (empty list: the promise holds)."""
    bad = []
    for i, (kind, src, dst) in enumerate(ops):
        if kind != "rename" or not dst.endswith("/label.json"):
            continue
        folder = str(Path(dst).parent)
        w = max((k for k in range(i) if ops[k][:2] == ("write", src)), default=None)
        if w is None or not _synced_between(ops, w, i, src):
            bad.append(f"{dst}: renamed before its data was synced")
        for name in ("mask.png", "confidence.png"):
            final = f"{folder}/{name}"
            r = max((k for k in range(i) if ops[k][0] == "rename" and ops[k][2] == final),
                    default=None)  # fmt: skip
            if r is None:
                if os.path.exists(final):
                    bad.append(f"{final}: in place before its label's rename, not renamed now")
                continue
            tmp = ops[r][1]
            w = max((k for k in range(r) if ops[k][:2] == ("write", tmp)), default=None)
            if w is None or not _synced_between(ops, w, r, tmp):
                bad.append(f"{final}: renamed before its data was synced")
            if not _synced_between(ops, r, i, folder):
                bad.append(f"{dst}: renamed before the rename of {name} was synced")
    return bad


def _label_a_batch(session_path: Path, run: str, record=None):
    """prepare_session, then one label_batch over every frame to do (recorded), in this
    process (the tasks a relabel worker runs)."""
    from labeler.batch.tasks import Batch, SessionJob, label_batch, prepare_session

    cfg = LabelerConfig()
    job = SessionJob(str(session_path), run, cfg.to_dict(), config_hash(cfg))
    todo = prepare_session(job).todo
    log = record() if record else None
    result = label_batch(Batch(job, tuple(tuple(k) for k in todo)))  # type: ignore[arg-type]
    return result, log


@pytest.mark.parametrize("syncfs", [True, False], ids=["syncfs", "fsync-each"])
def test_batch_labels_are_durable_before_their_label_json_appears(sim_session, monkeypatch, syncfs):
    s = Session.open(sim_session)
    _label_a_batch(sim_session, "warm")  # the background model into the cache, unrecorded
    result, log = _label_a_batch(sim_session, "durable", lambda: OpLog(monkeypatch, syncfs))
    labeled = [o for o in result.outcomes if o.status == "labeled"]
    assert len(labeled) == len(s.object_captures()) > 1
    renames = [op for op in log.ops if op[0] == "rename" and op[2].endswith("/label.json")]
    assert len(renames) == len(labeled)
    assert power_loss_violations(log.ops) == []
    syncs = sum(op[0] == "sync" for op in log.ops)
    if syncfs:  # a batch costs three syncs, not two per file
        assert syncs == 3
    assert not list(sim_session.rglob(".*.tmp-*"))
    for c in s.object_captures():
        folder = s.label_dir("durable", c)
        if (folder / "mask.png").exists():
            assert (folder / "mask.png").read_bytes() == (
                s.label_dir("warm", c) / "mask.png"
            ).read_bytes()


def test_relabeling_a_stale_label_removes_its_label_json_first(sim_session, monkeypatch):
    """A frame whose old label is not current: its label.json goes (durably) before the new
    PNGs are renamed over the old ones, so the old label never vouches for new files."""
    _label_a_batch(sim_session, "stale")
    s = Session.open(sim_session)
    c = s.object_captures()[0]
    lj = s.label_dir("stale", c) / "label.json"
    lj.write_text(lj.read_text().replace('"config_hash"', '"config_hash_was"'))  # not current
    _, log = _label_a_batch(sim_session, "stale", lambda: OpLog(monkeypatch, syncfs=False))
    ops = log.ops
    gone = next(k for k, op in enumerate(ops) if op[:2] == ("unlink", str(lj)))
    mask = next(k for k, op in enumerate(ops) if op[0] == "rename" and op[2].endswith(
        f"{c.pass_name}/view-{c.view:02d}/mask.png"))  # fmt: skip
    assert _synced_between(ops, gone, mask, str(lj.parent))
    assert power_loss_violations(ops) == []


def test_the_checker_catches_a_label_json_renamed_too_early(tmp_path, monkeypatch):
    """The same rule flags per-file atomic writes without their syncs, and a group whose
    marks were renamed together with its files."""
    log = OpLog(monkeypatch, syncfs=False)
    monkeypatch.setattr(atomic, "_fsync_dir", lambda folder: None)
    monkeypatch.setattr(os, "fsync", lambda fd: None)
    atomic.atomic_write_bytes(tmp_path / "v" / "mask.png", b"m")
    atomic.atomic_write_bytes(tmp_path / "v" / "label.json", b"{}")
    found = power_loss_violations(log.ops)
    assert any("label.json: renamed before its data was synced" in b for b in found)
    assert any("before the rename of mask.png was synced" in b for b in found)

    class TooEager(DurableGroup):
        def commit(self):  # one sync, then everything renamed at once
            atomic.make_durable(self.root, [t for t, _ in self._files + self._marks])
            for tmp, final in self._files + self._marks:
                os.replace(tmp, final)
            self._files, self._marks = [], []

    log.ops.clear()
    monkeypatch.undo()
    log = OpLog(monkeypatch, syncfs=True)
    g = TooEager(tmp_path)
    g.stage(tmp_path / "w" / "mask.png", b"m")
    g.stage(tmp_path / "w" / "label.json", b"{}", mark=True)
    g.commit()
    assert power_loss_violations(log.ops) == [
        f"{tmp_path}/w/label.json: renamed before the rename of mask.png was synced"
    ]


def test_disk_full_while_staging_keeps_nothing_partial(tmp_path):
    g = DurableGroup(tmp_path)
    g.stage(tmp_path / "a" / "mask.png", b"x" * 100)
    with atomic.simulate_disk_full(after_bytes=10), pytest.raises(atomic.DiskFullError) as e:
        g.stage(tmp_path / "a" / "confidence.png", b"y" * 100)
    assert str(tmp_path / "a" / "confidence.png") in str(e.value)
    assert list(tmp_path.rglob("*.png*")) == [] and len(g) == 0
    g.commit()  # nothing left to do
    assert not (tmp_path / "a" / "mask.png").exists()
