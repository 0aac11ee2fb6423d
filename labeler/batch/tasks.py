"""What runs on a relabel worker: `prepare_session`, `label_batch` and `finish_round`
(a round's consensus, once its views are labeled), their work units and results. All
three are plain functions of picklable dataclasses, so the process pool and Dask run the
same code; a worker keeps the sessions and background models it opened."""

from __future__ import annotations

import contextlib
import os
import socket
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datasets.errors import SessionError
from datasets.session import Session
from labeler.batch.worker_env import limit_threads
from labeler.config import LABELER_VERSION, LabelerConfig, config_hash, method_digest
from labeler.errors import LabelError

MODEL_CACHE = 2  # background models a worker keeps (a few MB each)


class WorkerMismatch(LabelError):
    """A worker runs another labeler (version or config defaults) than the client."""


class BadInput(LabelError):
    """An unreadable input (a capture file, a session's journal or background frames):
    with skip_bad it is reported and the rest is labeled; without, it stops the run."""


@dataclass(frozen=True)
class SessionJob:
    """What a worker needs to prepare one session: the path (shared by all workers), the
    run, and the config (as a dict, with its hash to check the worker rebuilt the same)."""

    session: str
    run: str
    config: dict[str, Any]
    config_hash: str
    labeler_version: str = LABELER_VERSION
    method_digest: str = field(default_factory=method_digest)


@dataclass(frozen=True)
class Batch:
    """A few frames (pass, view) of one session, to be labeled into `job.run`. rounds: the
    frames are whole rounds (what is to do of them), each round's together: a round gets
    its consensus in the batch, once its views are labeled."""

    job: SessionJob
    frames: tuple[tuple[str, int], ...]
    skip_bad: bool = False
    index: int = 0
    rounds: bool = False


@dataclass(frozen=True)
class RoundJob:
    """One round of a session whose views are all labeled into `job.run`: its consensus."""

    job: SessionJob
    pass_name: str


@dataclass
class RoundDone:
    session: str
    pass_name: str
    ran: bool  # False: the round's consensus was current already (a resumed run)
    seconds: float
    cpu_s: float
    worker: WorkerStats


@dataclass
class FrameOutcome:
    """status: "labeled" (by this batch), "done" (a current label was already there: a
    retried batch whose first worker died after labeling it), or "bad" (unreadable input:
    `file` and `error` say which and why)."""

    pass_name: str
    view: int
    status: str
    accepted: bool | None = None
    reason: str | None = None
    file: str | None = None
    error: str | None = None


@dataclass
class WorkerStats:
    """The worker process after a task: pid and host, RSS now and the peak RSS during the
    task (Linux VmHWM, reset at the task's start), threads of the process, OpenCV threads."""

    pid: int
    host: str
    rss_mb: float
    peak_mb: float
    threads: int
    cv2_threads: int
    omp_threads: str | None


@dataclass
class Prepared:
    session: str
    todo: list[tuple[str, int]]
    current: int
    model_sha256: str
    seconds: float
    worker: WorkerStats
    # rounds with no frame to do whose consensus is not current (their per-view labels are
    # written, the consensus is not: a run cut off between the two)
    unfused: list[str] = field(default_factory=list)


@dataclass
class BatchResult:
    session: str
    index: int
    outcomes: list[FrameOutcome]
    seconds: float
    cpu_s: float  # CPU time of the worker process during the batch
    worker: WorkerStats
    # stage -> [wall s, CPU s] summed over the batch's labeled frames: read, label, write
    # (the commit that makes the batch durable included), consensus (a rounds batch's
    # round consensus), other (the rest of the task)
    stages: dict[str, list[float]] = field(default_factory=dict)
    fused: list[str] = field(default_factory=list)  # rounds whose consensus ran here
    unfused: list[str] = field(default_factory=list)  # rounds left to the consensus phase


_SESSIONS: OrderedDict[tuple[str, int, int], Session] = OrderedDict()
_MODELS: OrderedDict[tuple[str, str], Any] = OrderedDict()


def _proc_status_mb(field_name: str) -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field_name + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _reset_peak() -> None:
    """Reset VmHWM to the current RSS (Linux clear_refs 5) so a task's peak is its own."""
    with contextlib.suppress(OSError):
        Path("/proc/self/clear_refs").write_text("5")


def _worker_stats() -> WorkerStats:
    import cv2

    try:
        threads = len(os.listdir("/proc/self/task"))
    except OSError:
        threads = -1
    return WorkerStats(
        pid=os.getpid(),
        host=socket.gethostname(),
        rss_mb=round(_proc_status_mb("VmRSS"), 1),
        peak_mb=round(_proc_status_mb("VmHWM"), 1),
        threads=threads,
        cv2_threads=int(cv2.getNumThreads()),
        omp_threads=os.environ.get("OMP_NUM_THREADS"),
    )


def _job_config(job: SessionJob) -> LabelerConfig:
    if (job.labeler_version, job.method_digest) != (LABELER_VERSION, method_digest()):
        raise WorkerMismatch(
            f"worker {socket.gethostname()} pid {os.getpid()} runs labeler {LABELER_VERSION} "
            f"(method {method_digest()}), the client {job.labeler_version} (method "
            f"{job.method_digest}); install the same robolabel on every worker"
        )
    try:
        cfg = LabelerConfig.from_dict(job.config)
    except (LabelError, TypeError) as e:
        raise WorkerMismatch(
            f"worker {socket.gethostname()} pid {os.getpid()} cannot rebuild the client's "
            f"config ({e}); the labeler code differs (install the same robolabel everywhere; "
            "restart long-lived workers)"
        ) from None
    if config_hash(cfg) != job.config_hash:
        raise WorkerMismatch(
            f"worker {socket.gethostname()}: the config rebuilt from the task hashes to "
            f"{config_hash(cfg)[:12]}, the client's to {job.config_hash[:12]}; the labeler "
            "code differs (install the same robolabel everywhere; restart long-lived workers)"
        )
    return cfg


def _open_session(path: str) -> Session:
    """Session of a path, kept while its journal is unchanged (a few per worker)."""
    st = (Path(path) / "journal.jsonl").stat()
    key = (path, st.st_mtime_ns, st.st_size)
    s = _SESSIONS.get(key)
    if s is None:
        s = Session.open(Path(path))
        _SESSIONS[key] = s
        while len(_SESSIONS) > 4:
            _SESSIONS.popitem(last=False)
    _SESSIONS.move_to_end(key)
    return s


def _session_model(session: Session, cfg: LabelerConfig, cfg_hash: str) -> Any:
    """The session's background frames and models (SessionBackgrounds): from this worker's
    memory, else loaded from the session cache (built and cached there when missing)."""
    from labeler.session_backgrounds import SessionBackgrounds

    key = (str(session.path), cfg_hash)
    model = _MODELS.get(key)
    if model is None:
        # every background frame kept decoded (~1.5 MB each at 640x480): a rounds batch
        # visits every view of the grid
        model = SessionBackgrounds(session, cfg)
        if not model.per_view:
            model.describe()  # build or load the session-wide model now (BadInput if it fails)
        _MODELS[key] = model
        while len(_MODELS) > MODEL_CACHE:
            _MODELS.popitem(last=False)
    _MODELS.move_to_end(key)
    return model


def prepare_session(job: SessionJob) -> Prepared:
    """Load (or build and cache) the session's background model, start the run, and list
    the object frames whose label in the run is not current."""
    from labeler import round_consensus as rc
    from labeler import run as runmod

    t0 = time.perf_counter()
    limit_threads()
    _reset_peak()
    cfg = _job_config(job)
    try:
        session = _open_session(job.session)
        model = _session_model(session, cfg, job.config_hash)
    except (SessionError, LabelError) as e:
        raise BadInput(str(e)) from None
    run_dir = runmod.start_run(session, job.run, cfg, model)  # a config change: LabelError
    todo: list[tuple[str, int]] = []
    current = 0
    for capture in session.object_captures():
        if runmod.label_is_current(session, capture, model, cfg, run_dir):
            current += 1
        else:
            todo.append(capture.key)
    unfused = []
    if rc.skip_reason(session, cfg) is None:
        busy = {p for p, _ in todo}
        unfused = [
            p for p in session.round_passes()
            if p not in busy and not rc.marker_is_current(session, p, cfg, run_dir)
        ]  # fmt: skip
    return Prepared(
        job.session, todo, current, model.describe().get("sha256", "per-view"),
        time.perf_counter() - t0, _worker_stats(), unfused,
    )  # fmt: skip


def label_batch(batch: Batch) -> BatchResult:
    """Label the frames of a batch with labeler.run.label_capture (idempotent: a frame with
    a current label is reported "done" and not redone). With skip_bad an unreadable input
    is reported "bad" and the batch goes on; without it, the error ends the batch. The
    batch's labels are staged in one DurableGroup and committed together at the end (three
    filesystem syncs per batch instead of six fsyncs per label); a worker killed before the
    commit leaves temp files only, and its frames are labeled again. A rounds batch holds
    each round's labels in memory until the round is labeled, then runs its consensus
    with them (_fuse_round): the round's final labels and its marker are committed at once,
    written once, and no label or depth image is read back."""
    from datasets.atomic import DurableGroup
    from labeler import run as runmod

    t0 = time.perf_counter()
    c0 = time.process_time()
    limit_threads()
    _reset_peak()
    job = batch.job
    cfg = _job_config(job)
    session = _open_session(job.session)
    model = _session_model(session, cfg, job.config_hash)
    run_dir = session.labels_root() / job.run
    outcomes: list[FrameOutcome] = []
    fused: dict[bool | None, list[str]] = {True: [], False: [], None: []}
    stages: dict[str, list[float]] = {k: [0.0, 0.0] for k in ("read", "label", "write")}
    group = DurableGroup(run_dir)
    this_round: list[tuple[Any, FrameOutcome]] = []
    try:
        for i, (pass_name, view) in enumerate(batch.frames):
            capture = session.get(pass_name, view)
            result = runmod.label_capture(
                session, capture, model, cfg, run_dir, group=group, hold=batch.rounds
            )
            for k, (wall, cpu) in result.stages.items():
                stages[k][0] += wall
                stages[k][1] += cpu
            outcomes.append(_outcome(result, batch.skip_bad))
            this_round.append((result, outcomes[-1]))
            following = batch.frames[i + 1][0] if i + 1 < len(batch.frames) else None
            if batch.rounds and following != pass_name:
                w0, c1 = time.perf_counter(), time.process_time()
                ran = _fuse_round(session, pass_name, this_round, model, cfg, run_dir, group)
                fused[ran].append(pass_name)
                acc = stages.setdefault("consensus", [0.0, 0.0])
                acc[0] += time.perf_counter() - w0
                acc[1] += time.process_time() - c1
            if following != pass_name:
                this_round = []
        w0, c1 = time.perf_counter(), time.process_time()
        group.commit()
    except BadInput:
        for result, _ in this_round:  # a rounds batch: its round is not whole
            if result.held is not None:
                result.held.write(group)  # per-view labels, consensus pending
        group.commit()  # the frames before it keep their labels
        raise
    except BaseException:
        group.discard()
        raise
    stages["write"][0] += time.perf_counter() - w0
    stages["write"][1] += time.process_time() - c1
    seconds, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    stages["other"] = [
        seconds - sum(v[0] for v in stages.values()),
        cpu_s - sum(v[1] for v in stages.values()),
    ]
    return BatchResult(
        job.session, batch.index, outcomes, seconds, cpu_s, _worker_stats(), stages,
        fused[True], fused[False],
    )  # fmt: skip


def _fuse_round(
    session: Session,
    pass_name: str,
    labeled: list[tuple[Any, FrameOutcome]],
    model: Any,
    cfg: LabelerConfig,
    run_dir: Path,
    group: Any,
) -> bool | None:
    """The consensus of a round whose frames to do this batch has labeled and holds
    (labeled: their CaptureResults and outcomes), staged in `group` with the round's
    marker; each outcome's verdict becomes the one after the consensus. A round with an
    unreadable frame, or whose other views' labels cannot be read, gets its per-view labels
    (consensus pending) and False: the driver's consensus phase, or the next run, finishes
    it. A round whose marker is current and that has nothing new is left alone (None)."""
    from labeler import round_consensus as rc

    held = {(r.pass_name, r.view): r.held for r, _ in labeled if r.held is not None}
    if not held and rc.marker_is_current(session, pass_name, cfg, run_dir):
        return None
    if all(o.status != "bad" for _, o in labeled):
        try:
            rc.finish_round(session, pass_name, model, cfg, run_dir, held=held, group=group)
        except LabelError:
            pass  # nothing staged yet: the views are written as labeled, below
        else:
            for r, o in labeled:
                if r.held is not None:
                    o.accepted, o.reason = bool(r.held.doc["accepted"]), r.held.doc["reason"]
            return True
    for files in held.values():
        files.write(group)
    return False


def finish_round(rj: RoundJob) -> RoundDone:
    """The round consensus of one round (labeler.round_consensus.finish_round: the views'
    masks corrected and rewritten, then the round's marker), on a worker, so that the
    rounds of a run are fused in parallel; a round whose marker is current is left alone."""
    from labeler import round_consensus as rc

    t0 = time.perf_counter()
    c0 = time.process_time()
    limit_threads()
    _reset_peak()
    cfg = _job_config(rj.job)
    session = _open_session(rj.job.session)
    model = _session_model(session, cfg, rj.job.config_hash)
    run_dir = session.labels_root() / rj.job.run
    ran = not rc.marker_is_current(session, rj.pass_name, cfg, run_dir)
    if ran:
        rc.finish_round(session, rj.pass_name, model, cfg, run_dir)
    return RoundDone(
        rj.job.session, rj.pass_name, ran, time.perf_counter() - t0,
        time.process_time() - c0, _worker_stats(),
    )  # fmt: skip


def _outcome(result: Any, skip_bad: bool) -> FrameOutcome:
    """The FrameOutcome of a CaptureResult; an unreadable input without skip_bad: BadInput."""
    if result.bad_input is not None:  # an unreadable capture file: no label written
        if not skip_bad:
            raise BadInput(result.bad_input)
        return FrameOutcome(
            result.pass_name, result.view, "bad",
            file=named_file(result.bad_input), error=result.bad_input,
        )  # fmt: skip
    return FrameOutcome(
        result.pass_name, result.view, "done" if result.skipped else "labeled",
        accepted=bool(result.accepted), reason=result.reason,
    )  # fmt: skip


def named_file(message: str) -> str | None:
    """The path an error message starts with ("<path>: ..."), when it names one."""
    head = message.split(": ", 1)[0]
    return head if ("/" in head or head.endswith(".png")) else None
