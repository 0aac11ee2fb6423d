"""`relabel`: open the sessions, lock their runs, submit prepare and batch tasks to an
executor (whole rounds per batch where rounds get a consensus: the batch fuses them; the
executor's `depth` of batches per worker in flight, a worker kept on one session:
pick_session), then a consensus task per round no batch fused, resubmit what a dead worker
lost, count the outcomes into a Summary."""

from __future__ import annotations

import queue
import time
from collections import Counter, deque
from collections.abc import Callable
from concurrent.futures import CancelledError
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from datasets.atomic import atomic_write_json
from datasets.errors import SessionError
from datasets.session import Session, iter_sessions, view_dir
from labeler.batch.executors import MAX_ATTEMPTS, DaskExecutor, ProcessPool, WorkerLost
from labeler.batch.progress import Counts, NoProgress
from labeler.batch.run_lock import RunLock, sweep_partial
from labeler.batch.summary import SUMMARY_JSON, Summary, reason_key
from labeler.batch.tasks import (
    BadInput,
    Batch,
    BatchResult,
    Prepared,
    RoundJob,
    SessionJob,
    WorkerStats,
    finish_round,
    label_batch,
    named_file,
    prepare_session,
)
from labeler.batch.worker_env import local_cpus, thread_env
from labeler.config import LABELER_VERSION, LabelerConfig, config_hash, load_config, method_digest
from labeler.errors import LabelError
from labeler.run import check_run_name

DEFAULT_BATCH = 8  # frames per task: ~1 s of work, small enough to balance the tail


def default_run_name(config: LabelerConfig) -> str:
    """Deterministic, so that the same command resumes the same run: version, config hash
    and method digest (a changed method starts a run of its own)."""
    return f"relabel-{LABELER_VERSION}-{config_hash(config)[:8]}-{method_digest()[:6]}"


def _resolve_config(config: LabelerConfig | Path | str | None) -> LabelerConfig:
    if isinstance(config, LabelerConfig):
        return config
    return load_config(None if config is None else Path(config))


@dataclass
class _Task:
    fn: Callable[[Any], Any]
    arg: Any
    session: str
    frames: int = 0
    attempts: int = 1

    @property
    def is_prepare(self) -> bool:
        return self.fn is prepare_session


def refuse_clutter(session: Session) -> None:
    """Clutter rounds build on the previous round's labels, so they are not independent
    frames to spread over workers: LabelError pointing to `robolabel label`."""
    from labeler.clutter import is_clutter_session

    if is_clutter_session(session):
        raise LabelError(
            f"{session.path}: a clutter session (collect --clutter) is labeled round by round, "
            "each on the previous round's labels; label it with `robolabel label "
            f"{session.path}` (relabel spreads independent frames only)"
        )


def relabel(
    archives: list[Path],
    run: str | None = None,
    config: LabelerConfig | Path | str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    local_cluster: bool = False,
    skip_bad: bool = False,
    progress: NoProgress | None = None,
    batch_size: int = DEFAULT_BATCH,
) -> Summary:
    """Label every object frame of the sessions in `archives` (sessions, or folders of
    sessions) into labels run `run` of each session, skipping frames whose label there is
    current. workers: local processes or LocalCluster workers (default: one per core);
    scheduler: address of a running Dask scheduler; local_cluster: start a LocalCluster.
    skip_bad: report unreadable inputs and label the rest (default: stop at the first,
    naming its file). Returns the Summary, also written to each session's run folder as
    relabel-summary.json."""
    if scheduler and local_cluster:
        raise LabelError("give either --scheduler ADDRESS or --local-cluster, not both")
    if workers is not None and workers < 1:
        raise LabelError(f"expected --workers >= 1, got {workers}")
    if batch_size < 1:
        raise LabelError(f"expected a batch size >= 1, got {batch_size}")
    cfg = _resolve_config(config)
    chash = config_hash(cfg)
    run = run or default_run_name(cfg)
    check_run_name(run)
    progress = progress or NoProgress()
    counts = Counts()
    bad: list[dict[str, Any]] = []
    per_session: dict[str, dict[str, int]] = {}
    sessions: list[Session] = []
    for path in iter_sessions([Path(a) for a in archives]):
        try:
            s = Session.open(path)
            refuse_clutter(s)
        except (SessionError, LabelError) as e:
            if not skip_bad:
                raise
            bad.append({"session": str(path), "file": named_file(str(e)), "error": str(e)})
            continue
        sessions.append(s)
        n = len(s.object_captures())
        counts.total += n
        per_session[str(s.path)] = {"frames": n, "labeled": 0, "skipped": 0, "recovered": 0,
                                    "rejected": 0, "bad": 0}  # fmt: skip
    t0 = time.perf_counter()
    locks: list[RunLock] = []
    with thread_env():
        executor: ProcessPool | DaskExecutor
        if scheduler or local_cluster:
            executor = DaskExecutor(scheduler, workers)
        else:
            executor = ProcessPool(workers or local_cpus())
        try:
            for s in sessions:
                locks.append(RunLock(s.labels_root() / run))
            for s in sessions:
                sweep_partial(s.labels_root() / run)
            summary = _drive(
                executor, t0, sessions, run, cfg, chash, skip_bad, progress, batch_size,
                counts, bad, per_session,
            )  # fmt: skip
            c0 = time.perf_counter()
            if _finish_rounds(
                executor, sessions, run, cfg, chash, bad, progress, summary.consensus
            ):
                summary.consensus_s = round(time.perf_counter() - c0, 3)
            summary.wall_s = round(time.perf_counter() - t0, 3)  # the consensus included
            done = summary.labeled + summary.recovered
            summary.fps = round(done / summary.wall_s, 3) if summary.wall_s > 0 else 0.0
            for s in sessions:
                sweep_partial(s.labels_root() / run)
                out = {**summary.to_json(), "this_session": per_session[str(s.path)]}
                atomic_write_json(s.labels_root() / run / SUMMARY_JSON, out)
            return summary
        finally:
            executor.close()
            for lock in locks:
                lock.release()


def _finish_rounds(
    executor: ProcessPool | DaskExecutor,
    sessions: list[Session],
    run: str,
    cfg: LabelerConfig,
    chash: str,
    bad: list[dict[str, Any]],
    progress: NoProgress,
    out: dict[str, Any],
) -> int:
    """The consensus phase, after the batches: the rounds no batch fused (out[session]
    ["unfused"], listed by the batches and the prepare tasks), one task per round on the
    workers (tasks.finish_round). A session with bad inputs in the run keeps the per-view
    labels of those rounds (they are not whole). out: per session, {"rounds": fused,
    "seconds": s, "cpu_s": s} (the workers' time, in the batches and here) or {"skipped":
    why}; "unfused" is replaced by "why_unfused" where rounds stay per-view. Returns the
    number of rounds it had to fuse."""
    bad_sessions = {b["session"] for b in bad}
    tasks = []
    for s in sessions:
        rec = out.get(str(s.path))
        if rec is None or "skipped" in rec:
            continue
        unfused = sorted(rec.pop("unfused", ()))
        if unfused and str(s.path) in bad_sessions:
            rec["why_unfused"] = {p: "bad inputs in the session" for p in unfused}
            continue
        job = SessionJob(str(s.path), run, cfg.to_dict(), chash)
        tasks += [RoundJob(job, p) for p in unfused]
    for done in _run_rounds(executor, tasks, progress):
        rec = out[done.session]
        rec["rounds"] += int(done.ran)
        rec["seconds"] = round(rec["seconds"] + done.seconds, 3)
        rec["cpu_s"] = round(rec["cpu_s"] + done.cpu_s, 3)
    return len(tasks)


def _run_rounds(
    executor: ProcessPool | DaskExecutor, tasks: list[RoundJob], progress: NoProgress
) -> list[Any]:
    """tasks.finish_round of every round on the executor, all at once; a round whose worker
    died (or whose task the pool dropped) is resubmitted, up to MAX_ATTEMPTS times, then
    LabelError; any other error is raised."""
    if not tasks:
        return []
    done_q: queue.SimpleQueue[Any] = queue.SimpleQueue()
    pending: dict[Any, tuple[RoundJob, int]] = {}
    results = []
    for rj in tasks:
        pending[executor.submit(finish_round, rj, done_q.put)] = (rj, 1)
    progress.rounds_start(len(tasks))
    try:
        while pending:
            try:
                fut = done_q.get(timeout=0.25)  # a timeout: Ctrl-C is seen at once
            except queue.Empty:
                continue
            rj, attempts = pending.pop(fut)
            try:
                results.append(executor.result(fut))
                progress.round_done(len(results))
            except (WorkerLost, CancelledError):
                if attempts >= MAX_ATTEMPTS:
                    raise LabelError(
                        f"{rj.job.session}: the worker died {attempts} times during the "
                        f"consensus of {rj.pass_name}"
                    ) from None
                pending[executor.submit(finish_round, rj, done_q.put)] = (rj, attempts + 1)
    except BaseException:
        executor.cancel(list(pending))
        raise
    finally:
        progress.rounds_stop()
    return results


def _drive(
    executor: ProcessPool | DaskExecutor,
    t0: float,
    sessions: list[Session],
    run: str,
    cfg: LabelerConfig,
    chash: str,
    skip_bad: bool,
    progress: NoProgress,
    batch_size: int,
    counts: Counts,
    bad: list[dict[str, Any]],
    per_session: dict[str, dict[str, int]],
) -> Summary:
    from labeler.round_consensus import skip_reason

    cfg_dict = cfg.to_dict()
    consensus: dict[str, Any] = {}  # per session: the rounds the batches fused, see Summary
    for s in sessions:
        why = skip_reason(s, cfg)
        consensus[str(s.path)] = (
            {"skipped": why} if why
            else {"rounds": 0, "seconds": 0.0, "cpu_s": 0.0, "unfused": set()}
        )  # fmt: skip
    reasons: Counter[str] = Counter()
    accepted = 0
    retried = 0
    prepare_done: float | None = None
    last_batch: float | None = None
    cpu_s = 0.0
    stage_s: dict[str, list[float]] = {}
    stage_frames = 0
    memory: dict[str, dict[str, Any]] = {}
    done_q: queue.SimpleQueue[Any] = queue.SimpleQueue()
    pending: dict[Any, _Task] = {}
    queued: dict[str, deque[_Task]] = {}  # per session: its label batches not sent yet

    def submit(task: _Task, worker: str | None = None) -> None:
        pending[executor.submit(task.fn, task.arg, done_q.put, worker)] = task

    def send_batches(prefer: str | None, worker: str | None = None) -> None:
        """`executor.depth` tasks per worker in flight. The slot a worker's finished task
        left takes a batch of the session it worked on (`prefer`; pick_session), sent to
        that worker (`worker`, where the executor can say which it was; a pool's free
        worker is the one that finished)."""
        while len(pending) < executor.workers * executor.depth:
            left = {k: len(q) for k, q in queued.items() if q}
            busy = Counter(t.session for t in pending.values())
            session = pick_session(left, busy, prefer)
            if session is None:
                return
            submit(queued[session].popleft(), worker)
            if counts.first_batch_sent is None:
                counts.first_batch_sent = time.perf_counter()
            # a slot left free besides the finished worker's: no one's session or worker
            prefer = worker = None

    def note_worker(w: WorkerStats, is_batch: bool) -> None:
        # first/last: peak RSS during the worker's first and last labeling batch (the
        # prepare tasks count for the maximum only): flat memory = last ~ first
        key = f"{w.host}:{w.pid}"
        m = memory.setdefault(key, {"tasks": 0, "first_peak_mb": None, "last_peak_mb": None,
                                    "max_peak_mb": 0.0, "last_rss_mb": 0.0, "threads": 0,
                                    "cv2_threads": w.cv2_threads, "omp_threads": w.omp_threads})  # fmt: skip
        m["tasks"] += 1
        m["max_peak_mb"] = max(m["max_peak_mb"], w.peak_mb)
        m["last_rss_mb"] = w.rss_mb
        m["threads"] = max(m["threads"], w.threads)
        if is_batch:
            if m["first_peak_mb"] is None:
                m["first_peak_mb"] = w.peak_mb
            m["last_peak_mb"] = w.peak_mb
            # the peak of the worker's batches number 1, 2, 4, 8, ...: a compact series
            # that shows whether memory grows with the frames a worker has labeled
            n = m["batches"] = m.get("batches", 0) + 1
            if n & (n - 1) == 0:
                m.setdefault("peak_mb_at_batch", {})[str(n)] = w.peak_mb

    try:
        progress.start(counts, executor.kind, executor.workers)
        for s in sessions:
            job = SessionJob(str(s.path), run, cfg_dict, chash)
            submit(_Task(prepare_session, job, str(s.path)))
        n_prepare = len(sessions)
        while pending or any(queued.values()):
            send_batches(None)  # slots a retry, a cancelled or a skipped task left free
            try:
                fut = done_q.get(timeout=0.25)
            except queue.Empty:
                progress.tick(counts)
                continue
            task = pending.pop(fut)
            try:
                value = executor.result(fut)
                where = executor.worker_of(fut)
            except WorkerLost:
                if task.attempts >= MAX_ATTEMPTS:
                    raise LabelError(
                        f"{task.session}: the worker died {task.attempts} times while "
                        f"{'preparing the session' if task.is_prepare else 'labeling a batch'}; "
                        "see the frames of that session"
                    ) from None
                task.attempts += 1
                retried += 1
                submit(task)
                continue
            except CancelledError:
                continue
            except BadInput as e:
                if task.is_prepare and skip_bad:
                    n_prepare -= 1
                    ps = per_session[task.session]
                    ps["bad"] = ps["frames"]
                    counts.bad += ps["frames"]
                    consensus[task.session] = {"skipped": "bad input: the session not prepared"}
                    bad.append({"session": task.session, "file": named_file(str(e)),
                                "error": str(e), "frames": ps["frames"]})  # fmt: skip
                    progress.tick(counts)
                    continue
                raise BadInput(f"{e}; pass --skip-bad to report it and label the rest") from None
            note_worker(value.worker, isinstance(value, BatchResult))
            ps = per_session[task.session]
            if isinstance(value, Prepared):
                n_prepare -= 1
                if n_prepare == 0:
                    prepare_done = time.perf_counter()
                counts.skipped += value.current
                ps["skipped"] += value.current
                job = task.arg
                rec = consensus[task.session]
                if "skipped" in rec:
                    # frames of one viewpoint together: a batch decodes each background once
                    todo = sorted(value.todo, key=lambda k: (k[1], k[0]))
                    chunks = [todo[i : i + batch_size] for i in range(0, len(todo), batch_size)]
                else:  # whole rounds: each gets its consensus in its batch
                    rec["unfused"].update(value.unfused)
                    chunks = round_batches(value.todo, batch_size)
                batches = queued.setdefault(task.session, deque())
                for i, chunk in enumerate(chunks):
                    frames = tuple((p, v) for p, v in chunk)
                    b = Batch(job, frames, skip_bad, i, rounds="skipped" not in rec)
                    batches.append(_Task(label_batch, b, task.session, len(frames)))
                send_batches(task.session, where)  # the worker that prepared it has its model
                progress.prepared(value, counts)
                continue
            last_batch = time.perf_counter()
            cpu_s += value.cpu_s
            for k, (wall, cpu) in value.stages.items():
                acc = stage_s.setdefault(k, [0.0, 0.0])
                acc[0] += wall
                acc[1] += cpu
            stage_frames += sum(o.status == "labeled" for o in value.outcomes)
            rec = consensus[task.session]
            if "skipped" not in rec:
                wall, cpu = value.stages.get("consensus", (0.0, 0.0))
                rec["rounds"] += len(value.fused)
                rec["seconds"] = round(rec["seconds"] + wall, 3)
                rec["cpu_s"] = round(rec["cpu_s"] + cpu, 3)
                rec["unfused"].update(value.unfused)
            for o in value.outcomes:
                if o.status == "bad":
                    counts.bad += 1
                    ps["bad"] += 1
                    bad.append({"session": task.session, "file": o.file, "error": o.error,
                                "frame": f"{o.pass_name}/{view_dir(o.view)}"})  # fmt: skip
                    continue
                if o.status == "done":
                    counts.recovered += 1
                    ps["recovered"] += 1
                else:
                    counts.labeled += 1
                    ps["labeled"] += 1
                if o.accepted:
                    accepted += 1
                else:
                    counts.rejected += 1
                    ps["rejected"] += 1
                    reasons[reason_key(o.reason)] += 1
            send_batches(task.session, where)
            progress.batch_done(value, counts)
    except BaseException:
        executor.cancel(list(pending))
        raise
    finally:
        progress.stop(counts)
    wall = time.perf_counter() - t0
    done = counts.labeled + counts.recovered
    label_s = (
        (last_batch - counts.first_batch_sent) if last_batch and counts.first_batch_sent else 0.0
    )
    return Summary(
        run=run,
        config_hash=chash,
        executor=executor.kind,
        workers=executor.workers,
        sessions=len(per_session),
        frames=counts.total,
        labeled=counts.labeled,
        skipped=counts.skipped,
        recovered=counts.recovered,
        accepted=accepted,
        rejected=counts.rejected,
        rejected_reasons=dict(reasons.most_common()),
        bad=bad,
        retried_batches=retried,
        wall_s=round(wall, 3),
        fps=round(done / wall, 3) if wall > 0 else 0.0,
        prepare_s=round((prepare_done or time.perf_counter()) - t0, 3),
        label_s=round(label_s, 3),
        label_fps=round(done / label_s, 3) if label_s > 0 else 0.0,
        cpu_ms_per_frame=round(1000 * cpu_s / done, 1) if done else 0.0,
        stages_ms={k: round(1000 * v[0] / max(stage_frames, 1), 2) for k, v in stage_s.items()},
        stages_cpu_ms={k: round(1000 * v[1] / max(stage_frames, 1), 2) for k, v in stage_s.items()},
        worker_memory=memory,
        per_session=per_session,
        consensus=consensus,
    )


def pick_session(left: dict[str, int], busy: Counter[str], prefer: str | None) -> str | None:
    """The session whose next batch a free worker gets. `prefer`, the session the worker
    just labeled or prepared, while it has batches left: the worker holds its background
    frames and model decoded (~0.23 s to load per session and worker at 640x480, ~6 ms a
    frame over a 75-frame session shared by two workers). Else the session with the most
    batches left (`left`) that no other worker is labeling (`busy`: its tasks in flight),
    so that sessions are shared between workers only at the end; None when none is left."""
    if prefer is not None and left.get(prefer, 0) > 0:
        return prefer
    live = [k for k, n in left.items() if n > 0]
    if not live:
        return None
    return max(live, key=lambda k: (busy[k] == 0, left[k]))


def round_batches(todo: list[tuple[str, int]], batch_size: int) -> list[list[tuple[str, int]]]:
    """The frames to do in whole rounds, as many rounds as fit in batch_size frames (at
    least one), each round's views in order."""
    rounds: dict[str, list[tuple[str, int]]] = {}
    for key in sorted(todo):
        rounds.setdefault(key[0], []).append(key)
    out: list[list[tuple[str, int]]] = []
    for frames in rounds.values():
        if out and len(out[-1]) + len(frames) <= batch_size:
            out[-1] += frames
        else:
            out.append(list(frames))
    return out
