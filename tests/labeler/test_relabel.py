"""Batch relabeling (labeler.batch, `robolabel relabel`): local process pool and a real
distributed.LocalCluster on tiny simulated sessions; killed workers, a killed and restarted
run, corrupt frames, idempotence, and identity with `robolabel label`."""

from __future__ import annotations

import hashlib
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from typer.testing import CliRunner

from collector.runner import collect_sim_session
from datasets.session import Session, view_dir
from labeler.background import load_background_model
from labeler.batch import SUMMARY_JSON, NoProgress, relabel
from labeler.batch.driver import pick_session
from labeler.batch.run_lock import LOCK_FILE, RunLock
from labeler.config import LabelerConfig, config_hash
from labeler.errors import LabelError
from robolabel import app

ROOT = Path(__file__).resolve().parents[2]
cli = CliRunner()


@pytest.fixture(scope="module")
def archive_src(tmp_path_factory) -> Path:
    """Two small sessions (five viewpoints, two object rounds: 10 object frames each) with
    their background models already in their caches."""
    from robot_io.sim.objects import CATALOG

    names = list(CATALOG)
    root = tmp_path_factory.mktemp("relabel-archive")
    for i, objs in enumerate([[names[2], names[6]], [names[8], names[0]]]):
        p = collect_sim_session(root / f"s{i}", objects=objs, rounds=1, grid="five", seed=10 + i)
        load_background_model(Session.open(p), LabelerConfig())
    return root


@pytest.fixture
def archive(archive_src, tmp_path) -> Path:
    dst = tmp_path / "archive"
    shutil.copytree(archive_src, dst)
    return dst


def sessions_of(archive: Path) -> list[Session]:
    return [Session.open(p) for p in sorted(archive.iterdir()) if Session.is_session(p)]


def frame_keys(archive: Path) -> set[tuple[str, str, int]]:
    return {(s.path.name, *c.key) for s in sessions_of(archive) for c in s.object_captures()}


def label_json(s: Session, run: str, key: tuple[str, int]) -> Path:
    return s.labels_root() / run / key[0] / view_dir(key[1]) / "label.json"


def tmp_files(archive: Path) -> list[Path]:
    return [p for p in archive.rglob(".*.tmp-*")]


def assert_run_complete(archive: Path, run: str) -> None:
    """Every object frame has a whole label.json of this run (parseable, with the config
    hash), a mask when accepted; no temp file anywhere."""
    chash = config_hash(LabelerConfig())
    for s in sessions_of(archive):
        for c in s.object_captures():
            p = label_json(s, run, c.key)
            assert p.is_file(), p
            d = json.loads(p.read_text())
            assert (d["pass"], d["view"]) == c.key
            assert d["provenance"]["config_hash"] == chash
            if d["accepted"]:
                assert (p.parent / "mask.png").is_file()
    assert tmp_files(archive) == []


def tree_digest(root: Path, skip: tuple[str, ...]) -> dict[str, str]:
    """sha256 of every file under root except below the relative folders in `skip`."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and not any(rel.startswith(s) for s in skip):
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


class Recorder(NoProgress):
    """Keeps every batch result; optionally SIGKILLs the worker that returned the first."""

    def __init__(self, kill_after: int | None = None):
        self.results = []
        self.kill_after = kill_after
        self.killed: int | None = None

    def batch_done(self, result, counts) -> None:
        self.results.append(result)
        if (
            self.kill_after is not None
            and self.killed is None
            and len(self.results) >= self.kill_after
        ):
            self.killed = result.worker.pid
            os.kill(self.killed, signal.SIGKILL)

    def reported(self) -> list[tuple[str, str, int]]:
        return [
            (Path(r.session).name, o.pass_name, o.view) for r in self.results for o in r.outcomes
        ]


# ---- the local process pool --------------------------------------------------------------


def test_pool_labels_everything_then_skips_everything(archive):
    keys = frame_keys(archive)
    before = tree_digest(archive, skip=("s0/labels/", "s1/labels/"))
    s = relabel([archive], run="r1", workers=2, batch_size=3)
    assert s.executor == "processes" and s.workers == 2
    assert s.frames == len(keys) == 20
    assert (s.labeled, s.skipped, s.recovered, len(s.bad)) == (20, 0, 0, 0)
    assert s.accepted + s.rejected == 20
    assert s.accepted >= 14, s.rejected_reasons  # simulated frames: most are labelable
    # each batch holds whole rounds and fuses them: every round's consensus ran in the
    # batches (a stage of their time), none was left for a phase after them
    assert sum(v["rounds"] for v in s.consensus.values()) == 4 and s.consensus_s == 0
    assert s.stages_ms["consensus"] > 0 and s.fps == pytest.approx(20 / s.wall_s, rel=1e-3)
    assert_run_complete(archive, "r1")
    # workers ran with one compute thread
    assert s.worker_memory and all(
        m["cv2_threads"] == 1 and m["omp_threads"] == "1" for m in s.worker_memory.values()
    )
    # captures, caches and everything else outside labels/r1 untouched
    assert tree_digest(archive, skip=("s0/labels/", "s1/labels/")) == before
    assert {p.parent.name for p in archive.rglob("labels/*")} == {"labels"}
    for sess in sessions_of(archive):
        assert sess.label_runs() == ["r1"]
        summary = json.loads((sess.labels_root() / "r1" / SUMMARY_JSON).read_text())
        assert summary["labeled"] == 20 and summary["this_session"]["labeled"] == 10
        assert not (sess.labels_root() / "r1" / LOCK_FILE).exists()
    stamps = {p: p.stat().st_mtime_ns for p in archive.rglob("label.json")}
    # idempotent: the same command again skips every frame and writes no label
    again = relabel([archive], run="r1", workers=2)
    assert (again.labeled, again.skipped, again.recovered) == (0, 20, 0)
    assert {p: p.stat().st_mtime_ns for p in archive.rglob("label.json")} == stamps


def test_the_workers_round_consensus_equals_label_sessions(archive):
    """relabel fuses each round in its batch, on labels held in memory: the same masks,
    confidence maps and verdicts as `robolabel label`, which writes each view's label,
    then reads the round's back for the consensus and rewrites them."""
    from labeler.run import label_session

    s = relabel([archive], run="pool", workers=2, batch_size=3)
    rounds = sum(len(sess.round_passes()) for sess in sessions_of(archive))
    assert rounds >= 2 and sum(v["rounds"] for v in s.consensus.values()) == rounds
    for sess in sessions_of(archive):
        label_session(sess.path, run="plain", overlays=False)
        for c in sess.object_captures():
            pool, plain = sess.label_dir("pool", c), sess.label_dir("plain", c)
            for name in ("mask.png", "confidence.png"):
                assert (pool / name).read_bytes() == (plain / name).read_bytes(), pool / name
            a, b = (json.loads((d / "label.json").read_text()) for d in (pool, plain))
            assert a["consensus"]["ran"] and a["consensus"] == b["consensus"], pool
            assert (a["accepted"], a["quality"], a["reason"]) == (
                b["accepted"], b["quality"], b["reason"],
            )  # fmt: skip


def test_pool_worker_sigkill_retries_its_batches(archive):
    rec = Recorder(kill_after=1)
    s = relabel([archive], run="k", workers=2, batch_size=2, progress=rec)
    assert rec.killed is not None
    assert s.retried_batches >= 1  # the pool broke and its unfinished batches were resent
    # every frame reported exactly once, as labeled or recovered, never twice
    reported = rec.reported()
    assert sorted(reported) == sorted(frame_keys(archive))
    assert s.labeled + s.recovered == 20 and s.skipped == 0
    assert_run_complete(archive, "k")
    assert len({r.worker.pid for r in rec.results} - {rec.killed}) >= 1  # a new pool finished


def test_corrupt_frame_is_reported_and_the_rest_labeled(archive):
    s0 = sessions_of(archive)[0]
    victim = s0.object_captures()[3]
    color = s0.path / victim.files["color"]
    color.write_bytes(color.read_bytes()[:200])  # truncated PNG
    # without --skip-bad: the run stops with one line naming the file
    r = cli.invoke(app, ["relabel", str(archive), "--run", "c", "--workers", "1"])
    assert r.exit_code == 1, r.output
    assert str(color) in r.output.replace("\n", "") and "--skip-bad" in r.output
    assert "Traceback" not in r.output
    # the views of its round labeled before it keep their (per-view) labels
    before = [c for c in s0.captures(victim.pass_name) if c.view < victim.view]
    assert before
    for c in before:
        rec = json.loads(label_json(s0, "c", c.key).read_text())
        assert rec["consensus"] == {"ran": False, "pending": True}, rec["consensus"]
    s = relabel([archive], run="c", workers=2, skip_bad=True, batch_size=4)
    assert len(s.bad) == 1 and s.bad[0]["file"] == str(color)
    assert s.bad[0]["frame"] == f"{victim.pass_name}/{view_dir(victim.view)}"
    assert s.labeled + s.skipped == 19
    assert not label_json(s0, "c", victim.key).exists()
    for sess in sessions_of(archive):
        for c in sess.object_captures():
            if (sess.path, c.key) != (s0.path, victim.key):
                assert label_json(sess, "c", c.key).is_file()
                # the victim's round is not whole: its views keep their per-view labels;
                # every other round was fused in its batch
                rec = json.loads(label_json(sess, "c", c.key).read_text())["consensus"]
                whole = (sess.path, c.pass_name) != (s0.path, victim.pass_name)
                assert rec["ran"] is whole and rec.get("pending") is (not whole or None)
    assert s.consensus[str(s0.path)]["why_unfused"] == {
        victim.pass_name: "bad inputs in the session"
    }
    assert tmp_files(archive) == []


def test_corrupt_background_frame_is_reported(archive):
    s1 = sessions_of(archive)[1]
    bg = s1.background(4)
    depth = s1.path / bg.files["depth"]
    depth.write_bytes(b"not a png")
    s = relabel([archive], run="cb", workers=2, skip_bad=True)
    victims = [c for c in s1.object_captures() if c.view == 4]
    assert len(victims) == 2
    assert sorted(b["frame"] for b in s.bad) == sorted(
        f"{c.pass_name}/{view_dir(c.view)}" for c in victims
    )
    assert all(b["file"] == str(depth) for b in s.bad)
    assert s.labeled == 18 and s.per_session[str(s1.path)]["bad"] == 2
    for c in victims:
        assert not label_json(s1, "cb", c.key).exists()


def test_refusals(archive):
    with pytest.raises(LabelError, match="not both"):
        relabel([archive], scheduler="tcp://127.0.0.1:1", local_cluster=True)
    with pytest.raises(LabelError, match="run name"):
        relabel([archive], run="../x")
    # a run is tied to one config: another config into it is refused, nothing relabeled
    relabel([archive], run="cfg", workers=1)
    other = LabelerConfig()
    other.quality.min_quality = 0.7
    stamps = {p: p.stat().st_mtime_ns for p in archive.rglob("label.json")}
    with pytest.raises(LabelError, match="new --run"):
        relabel([archive], run="cfg", config=other, workers=1)
    assert {p: p.stat().st_mtime_ns for p in archive.rglob("label.json")} == stamps
    # and to one method: a run an older labeler made (its run.json says so) is refused too
    for record in archive.glob("*/labels/cfg/run.json"):
        doc = json.loads(record.read_text())
        record.write_text(json.dumps({**doc, "labeler_version": "0.2.0"}))
    with pytest.raises(LabelError, match="mix two methods"):
        relabel([archive], run="cfg", workers=1)
    assert {p: p.stat().st_mtime_ns for p in archive.rglob("label.json")} == stamps
    s0 = sessions_of(archive)[0]
    lock = RunLock(s0.labels_root() / "busy")
    try:
        with pytest.raises(LabelError, match="another relabel"):
            relabel([archive], run="busy", workers=1)
    finally:
        lock.release()


def test_a_label_of_another_method_is_not_current(archive, monkeypatch):
    """A label the same config made with other labeler code is redone, not kept: the
    method digest is part of what makes a label current."""
    from labeler import run as runmod
    from labeler.session_backgrounds import SessionBackgrounds

    relabel([archive], run="m", workers=1)
    s = sessions_of(archive)[0]
    cfg = LabelerConfig()
    bgs, run_dir = SessionBackgrounds(s, cfg), s.labels_root() / "m"
    capture = s.object_captures()[0]
    assert runmod.label_is_current(s, capture, bgs, cfg, run_dir)
    monkeypatch.setattr(runmod, "method_digest", lambda: "0" * 12)
    assert not runmod.label_is_current(s, capture, bgs, cfg, run_dir)
    with pytest.raises(LabelError, match="mix two methods"):
        runmod.start_run(s, "m", cfg, bgs)


def test_cli_relabel(archive):
    r = cli.invoke(app, ["relabel", str(archive), "--run", "cli", "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert "labeled" in r.output and "20" in r.output
    # the rounds were fused in the batches: a stage of the time table
    assert "rounds fused (round consensus)" in r.output and "consensus " in r.output, r.output
    assert_run_complete(archive, "cli")
    r = cli.invoke(app, ["relabel", str(archive), "--scheduler", "tcp://x:1", "--local-cluster"])
    assert r.exit_code != 0
    r = cli.invoke(app, ["relabel", str(archive / "nope")])
    assert r.exit_code == 1 and "nope" in r.output


def test_rounds_left_per_view_get_their_consensus_after_the_batches(archive, monkeypatch):
    """A run whose labels are per-view only, their consensus pending (`robolabel label` cut
    off between the two steps, here: its consensus step left out): relabel labels nothing,
    fuses each round in a task of its own after the batches (with its progress bar), and
    gives the labels of a whole `robolabel label`."""
    from labeler import run as runmod

    with monkeypatch.context() as m:
        m.setattr(runmod, "finish_rounds", lambda *a, **k: {"rounds": 0})
        for sess in sessions_of(archive):
            runmod.label_session(sess.path, run="cut", overlays=False)
    assert not list(archive.rglob("cut/*/consensus.json"))
    r = cli.invoke(app, ["relabel", str(archive), "--run", "cut", "--workers", "2"])
    assert r.exit_code == 0, r.output
    bar = [line for line in r.output.splitlines() if line.startswith("round consensus")]
    assert bar and "4/4" in bar[-1], r.output
    assert "of it, rounds fused after the batches" in r.output
    summary = json.loads((archive / "s0" / "labels" / "cut" / SUMMARY_JSON).read_text())
    assert (summary["labeled"], summary["skipped"]) == (0, 20)
    assert sum(v["rounds"] for v in summary["consensus"].values()) == 4
    for sess in sessions_of(archive):
        runmod.label_session(sess.path, run="whole", overlays=False)
        for c in sess.object_captures():
            cut, whole = sess.label_dir("cut", c), sess.label_dir("whole", c)
            assert (cut / "mask.png").read_bytes() == (whole / "mask.png").read_bytes()
            a, b = (_strip(json.loads((d / "label.json").read_text())) for d in (cut, whole))
            assert a == b, cut


# ---- a whole run killed and restarted (a real subprocess) --------------------------------


def test_killed_run_restarted_labels_only_what_is_missing(archive):
    for i in (2, 3):  # four sessions, 40 frames: room to kill the run part way
        shutil.copytree(archive / f"s{i - 2}", archive / f"s{i}")
    total = len(frame_keys(archive))
    cmd = [sys.executable, "-m", "robolabel", "relabel", str(archive), "--run", "kr",
           "--workers", "1", "--batch-size", "1"]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.time() + 120
    try:  # until a round is whole: its labels and its consensus marker, committed at once
        while time.time() < deadline and not list(archive.rglob("kr/*/consensus.json")):
            assert p.poll() is None, p.stderr.read().decode()[-2000:]
            time.sleep(0.01)
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # the coordinator and its worker processes
        p.wait()
    while True:  # until every process of the group is gone
        try:
            os.killpg(p.pid, 0)
            time.sleep(0.05)
        except ProcessLookupError:
            break
    # whatever was written is whole. A round is current when its marker is there (a kill
    # between the renames of a round's commit leaves labels without it: labeled again);
    # the per-view labeling time of a label identifies its labeling
    done = {
        q: json.loads(q.read_text())["timing_ms"]
        for q in archive.rglob("kr/**/label.json")
        if (q.parent.parent / "consensus.json").is_file()
    }
    assert 5 <= len(done) < total, (len(done), total)
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert_run_complete(archive, "kr")
    summary = json.loads((archive / "s0" / "labels" / "kr" / SUMMARY_JSON).read_text())
    assert (summary["skipped"], summary["labeled"]) == (len(done), total - len(done)), summary
    # the frames labeled before the kill were not labeled again
    assert {q: json.loads(q.read_text())["timing_ms"] for q in done} == done
    assert all(json.loads(q.read_text())["consensus"]["ran"] for q in done)


# ---- a real distributed.LocalCluster -----------------------------------------------------


def _strip(label: dict) -> dict:
    return {k: v for k, v in label.items() if k != "timing_ms"}


def test_local_cluster_matches_robolabel_label(archive):
    """`robolabel relabel --local-cluster` writes the labels `robolabel label` writes."""
    for s in sessions_of(archive):
        r = cli.invoke(app, ["label", str(s.path), "--run", "single"])
        assert r.exit_code == 0, r.output
    env = dict(os.environ)
    s = relabel([archive], run="dist", workers=2, local_cluster=True, batch_size=3)
    assert s.executor == "dask-local-cluster" and s.labeled == 20
    assert len(s.worker_memory) == 2 and all(
        m["cv2_threads"] == 1 and m["omp_threads"] == "1" for m in s.worker_memory.values()
    )
    assert dict(os.environ) == env  # the nanny's pre-spawn variables did not leak into ours
    for sess in sessions_of(archive):
        for c in sess.object_captures():
            a = label_json(sess, "single", c.key).parent
            b = label_json(sess, "dist", c.key).parent
            assert _strip(json.loads((a / "label.json").read_text())) == _strip(
                json.loads((b / "label.json").read_text())
            ), c.key
            for name in ("mask.png", "confidence.png"):
                assert (a / name).is_file() == (b / name).is_file(), (c.key, name)
                if (a / name).is_file():
                    assert (a / name).read_bytes() == (b / name).read_bytes(), (c.key, name)


def test_local_cluster_worker_sigkill(archive):
    rec = Recorder(kill_after=1)
    s = relabel([archive], run="dk", workers=2, local_cluster=True, batch_size=2, progress=rec)
    assert rec.killed is not None
    with pytest.raises(ProcessLookupError):
        os.kill(rec.killed, 0)
    assert sorted(rec.reported()) == sorted(frame_keys(archive))
    assert s.labeled + s.recovered == 20 and s.skipped == 0
    pids = {r.worker.pid for r in rec.results}
    assert len(pids - {rec.killed}) >= 1
    assert_run_complete(archive, "dk")
    again = relabel([archive], run="dk", workers=2, local_cluster=True)
    assert (again.labeled, again.skipped) == (0, 20)


def test_dask_runs_a_task_on_the_worker_it_is_sent_to():
    """DaskExecutor.submit(..., worker): the task runs on that worker, and worker_of names the
    worker that ran it (the driver sends a session's next batch where its model is decoded,
    two tasks per worker in flight). Eight 50 ms tasks queue on one worker while the other
    idles: a scheduler that steals work moves some of them (it did, in CI); the executor's
    LocalCluster does not steal."""
    from labeler.batch.executors import DaskExecutor

    def pid_after_a_while(_):  # defined here: sent to the workers by value
        time.sleep(0.05)
        return os.getpid()

    ex = DaskExecutor(None, 2)
    try:
        assert ex.depth == 2
        done: queue.SimpleQueue = queue.SimpleQueue()
        addresses = sorted(ex.client.scheduler_info()["workers"])
        assert len(addresses) == 2
        pid_of = {}
        for a in addresses:
            futs = [ex.submit(pid_after_a_while, None, done.put, a) for _ in range(8)]
            pids = {ex.result(f) for f in futs}
            assert len(pids) == 1, (a, pids)
            assert {ex.worker_of(f) for f in futs} == {a}
            pid_of[a] = pids.pop()
        assert len(set(pid_of.values())) == 2
    finally:
        ex.close()


def test_worker_undoes_dask_malloc_trim_setting():
    """With MALLOC_TRIM_THRESHOLD_ set (as Dask's nanny does) a worker re-enables large
    buffer reuse; without it, glibc's own tuning is left alone."""
    code = "from labeler.batch.worker_env import _restore_malloc_reuse as r; print(r())"
    for value, expect in (("65536", "True"), (None, "False")):
        env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
        if value:
            env["MALLOC_TRIM_THRESHOLD_"] = value
        out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.strip()  # fmt: skip
        assert out == expect


@pytest.mark.slow
def test_bench_relabel_cli(tmp_path):
    r = cli.invoke(
        app,
        ["bench", "relabel", "--frames", "30", "--archive", str(tmp_path), "--repeat", "2",
         "--json"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output)
    assert rep["frames"] == 75 and set(rep["runs"]) == {"pool-1", "pool-2", "local-cluster-2"}
    # two rounds, the second reversed; each ratio is the geometric mean of the rounds'
    assert rep["round_order"] == [["pool-1", "pool-2", "local-cluster-2"],
                                  ["local-cluster-2", "pool-2", "pool-1"]]  # fmt: skip
    assert all(len(rounds) == 2 for rounds in rep["all_rounds"].values())
    for key, value in rep["ratios"].items():
        a, b = (r[key] for r in rep["round_ratios"])
        assert value == pytest.approx((a * b) ** 0.5, abs=1e-3)
        assert rep["ratio_spread"][key] == [min(a, b), max(a, b)]
    for run in rep["runs"].values():
        assert run["labeled"] == 75 and run["fps"] > 0 and run["memory"]
        # the stages of a run add up to its workers' time: CPU per frame within rounding
        assert set(run["stages_ms"]) == {"read", "label", "write", "consensus", "other"}
        assert sum(run["stages_cpu_ms"].values()) == pytest.approx(run["cpu_ms_per_frame"], abs=0.5)
        assert min(run["stages_ms"][k] for k in ("read", "label", "write", "consensus")) > 0
    assert rep["stages_ms"] == rep["runs"]["pool-1"]["stages_ms"]
    assert len(rep["runs"]["pool-2"]["memory"]) == 2
    assert rep["projection"]["seconds"] > 0
    # the round consensus runs in the batches (a fresh run leaves no round for a phase
    # after them): the projection's rate is the batches' steady rate
    for run in rep["runs"].values():
        assert run["consensus_s"] == 0
        # the same rate, each rounded from its own figures (label_s to the ms, fps to 0.01)
        assert run["steady_fps_with_consensus"] == pytest.approx(run["label_fps"], rel=2e-3)
        assert run["consensus_ms_per_frame"] == run["stages_ms"]["consensus"]
    proj = rep["projection"]
    assert proj["at_fps"] == max(r["steady_fps_with_consensus"] for r in rep["runs"].values())
    assert proj["at_fps"] == pytest.approx(proj["batches_fps"], rel=2e-3)
    assert proj["consensus_ms_per_frame"] > 0
    # the bench's runs are gone, the archive stays for the next bench
    assert not list(tmp_path.rglob("labels/bench-*/*"))


def test_scheduler_address_of_a_running_cluster(archive):
    """--scheduler: the same tasks on a cluster this run did not start (and leaves running)."""
    from distributed import Client, LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as lc:
        with Client(lc) as c:
            pids = set(c.run(os.getpid).values())
        r = cli.invoke(
            app, ["relabel", str(archive), "--run", "ext", "--scheduler", lc.scheduler_address]
        )
        assert r.exit_code == 0, r.output
        assert_run_complete(archive, "ext")
        summary = json.loads((archive / "s1" / "labels" / "ext" / SUMMARY_JSON).read_text())
        assert summary["executor"] == "dask" and summary["workers"] == 2
        assert {int(k.rsplit(":", 1)[1]) for k in summary["worker_memory"]} <= pids
        assert len(lc.scheduler_info["workers"]) == 2  # still up


@pytest.mark.slow
def test_unreachable_scheduler_is_one_line_and_writes_nothing(archive):
    r = cli.invoke(app, ["relabel", str(archive), "--run", "x", "--scheduler", "tcp://127.0.0.1:9"])
    assert r.exit_code == 1 and "dask scheduler" in r.output and "Traceback" not in r.output
    assert not list(archive.rglob("labels"))  # after the connect timeout (15 s)


def test_a_free_worker_keeps_its_session_and_shares_one_only_at_the_end():
    """pick_session: the session the worker just labeled while it has batches left; else
    the one with the most left that no other worker labels; a busy one only when no other
    is left; None when nothing is."""
    busy = Counter({"a": 1})  # another worker labels session a
    assert pick_session({"a": 3, "b": 1, "c": 2}, busy, prefer="b") == "b"
    assert pick_session({"a": 3, "b": 0, "c": 2}, busy, prefer="b") == "c"
    assert pick_session({"a": 3, "c": 2}, busy, prefer=None) == "c"
    assert pick_session({"a": 3, "c": 2}, Counter(), prefer=None) == "a"
    assert pick_session({"a": 3, "b": 0}, busy, prefer="b") == "a"  # the tail: shared
    assert pick_session({"a": 0}, busy, prefer="a") is None
    assert pick_session({}, Counter(), prefer=None) is None
