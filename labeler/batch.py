"""Batch relabeling: many sessions into one labels run each, on local processes or on Dask.

    summary = relabel([Path("archive")], run="v2")                          # local processes
    summary = relabel([Path("archive")], run="v2", scheduler="tcp://head:8786")  # a cluster
    summary = relabel([Path("archive")], run="v2", local_cluster=True)      # a LocalCluster

The unit of work is a batch of frames of ONE session. Every executor runs the same two task
functions on its workers:

- `prepare_session`: load the session's background model (built once and cached under
  <session>/cache/ by labeler.background), start the run (run.json) and list the frames
  whose label in the run is not current (labeler.run decides; same config hash and input
  hashes = current);
- `label_batch`: label those frames with `labeler.run.label_capture`, the function
  `robolabel label` uses, so both commands write identical labels. A worker keeps the last
  models it loaded, so the batches of a session reuse that session's model; a batch holds
  frames of the same viewpoints (all rounds of view 0, then view 1, ...), so it decodes
  each background frame once.

Idempotent and resumable: a current label is never redone, so a killed run restarted with
the same command labels only what is missing. A lost worker: Dask reschedules its tasks on
the others; a broken process pool is replaced and its unfinished batches are resubmitted
(each at most MAX_ATTEMPTS times). label_capture writes every file atomically, label.json
last; the temp files a killed writer leaves are swept from the run's folder (and only
there) at the start and the end of a relabel. A lock file in the run's folder keeps two
relabels out of the same run. Nothing outside <session>/labels/<run>/ and <session>/cache/
is written.

Why a ProcessPoolExecutor (spawn) by default rather than a LocalCluster: the same throughput
(see `robolabel bench relabel`) with less around it: no scheduler, no nanny processes, no
ports or worker folders, about a second less start-up. `spawn` (not fork) because the parent
has already initialised OpenMP, Open3D and OpenCV thread pools, which a forked child inherits
broken. Worker threads: OMP/OpenBLAS/MKL thread counts must be 1 before numpy loads in the
worker, and a spawned worker re-imports the parent's main module before any initializer
runs, so the variables are set in the parent's environment while the pool lives (its own
libraries are loaded already and ignore them); the initializer then sets OpenCV to one
thread and ignores SIGINT (the parent shuts the pool down). Dask's nanny sets the same
variables before it spawns a worker (distributed.nanny.pre-spawn-environ), and both paths
call `limit_threads()` in the task itself. The nanny also sets MALLOC_TRIM_THRESHOLD_, which
costs this workload 30% more CPU per frame (see `_restore_malloc_reuse`); the task undoes
that in the worker, so a LocalCluster or any `dask worker` runs at the pool's speed.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import queue
import re
import signal
import socket
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import CancelledError, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from datasets.atomic import atomic_write_json
from datasets.errors import SessionError
from datasets.session import Session, iter_sessions, view_dir
from labeler.config import LABELER_VERSION, LabelerConfig, config_hash, load_config
from labeler.errors import LabelError

THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
}
SUMMARY_JSON = "relabel-summary.json"
LOCK_FILE = ".relabel.lock"
MAX_ATTEMPTS = 3  # a batch whose worker died this many times fails the run
DEFAULT_BATCH = 8  # frames per task: ~1 s of work, small enough to balance the tail
MODEL_CACHE = 2  # background models a worker keeps (a few MB each)
_RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


# ---- work units and results ----------------------------------------------------------------


@dataclass(frozen=True)
class SessionJob:
    """What a worker needs to prepare one session: the path (shared by all workers), the
    run, and the config (as a dict, with its hash to check the worker rebuilt the same)."""

    session: str
    run: str
    config: dict[str, Any]
    config_hash: str
    labeler_version: str = LABELER_VERSION


@dataclass(frozen=True)
class Batch:
    """A few frames (pass, view) of one session, to be labeled into `job.run`."""

    job: SessionJob
    frames: tuple[tuple[str, int], ...]
    skip_bad: bool = False
    index: int = 0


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


@dataclass
class BatchResult:
    session: str
    index: int
    outcomes: list[FrameOutcome]
    seconds: float
    cpu_s: float  # CPU time of the worker process during the batch
    worker: WorkerStats


# ---- worker side ---------------------------------------------------------------------------

_SESSIONS: OrderedDict[tuple[str, int, int], Session] = OrderedDict()
_MODELS: OrderedDict[tuple[str, str], Any] = OrderedDict()
_LIMITED = False


def limit_threads() -> None:
    """One compute thread per worker process: the env vars (for what loads later), OpenCV.
    Idempotent; called by the pool initializer and by every task (Dask workers)."""
    global _LIMITED
    if _LIMITED:
        return
    for k, v in THREAD_ENV.items():
        os.environ.setdefault(k, v)
    import cv2

    cv2.setNumThreads(1)
    _restore_malloc_reuse()
    _LIMITED = True


MALLOC_ENV = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_")


def _restore_malloc_reuse() -> bool:
    """Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536 (to hand freed memory
    back to the OS). Setting any glibc malloc threshold turns off glibc's dynamic mmap
    threshold, so every image-sized array of every frame becomes a fresh mmap with its page
    faults: +30% CPU per frame here. When one is set, put back what the dynamic tuning
    reaches (mmap above 32 MiB, trim above 64 MiB), so freed frame buffers are reused."""
    if not any(k in os.environ for k in MALLOC_ENV):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)) and bool(
        libc.mallopt(M_TRIM_THRESHOLD, 64 << 20)
    )


def _pool_worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    limit_threads()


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
    if job.labeler_version != LABELER_VERSION:
        raise WorkerMismatch(
            f"worker {socket.gethostname()} pid {os.getpid()} runs labeler {LABELER_VERSION}, "
            f"the client {job.labeler_version}; install the same robolabel on every worker"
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
        model = SessionBackgrounds(session, cfg, keep_frames=4)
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
    return Prepared(
        job.session, todo, current, model.describe().get("sha256", "per-view"),
        time.perf_counter() - t0, _worker_stats(),
    )  # fmt: skip


def label_batch(batch: Batch) -> BatchResult:
    """Label the frames of a batch with labeler.run.label_capture (idempotent: a frame with
    a current label is reported "done" and not redone). With skip_bad an unreadable input
    is reported "bad" and the batch goes on; without it, the error ends the batch."""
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
    for pass_name, view in batch.frames:
        capture = session.get(pass_name, view)
        result = runmod.label_capture(session, capture, model, cfg, run_dir)
        if result.bad_input is not None:  # an unreadable capture file: no label written
            if not batch.skip_bad:
                raise BadInput(result.bad_input)
            outcomes.append(
                FrameOutcome(
                    pass_name,
                    view,
                    "bad",
                    file=_named_file(result.bad_input),
                    error=result.bad_input,
                )
            )
            continue
        outcomes.append(
            FrameOutcome(
                pass_name,
                view,
                "done" if result.skipped else "labeled",
                accepted=bool(result.accepted),
                reason=result.reason,
            )
        )
    return BatchResult(
        job.session,
        batch.index,
        outcomes,
        time.perf_counter() - t0,
        time.process_time() - c0,
        _worker_stats(),
    )


def _named_file(message: str) -> str | None:
    """The path an error message starts with ("<path>: ..."), when it names one."""
    head = message.split(": ", 1)[0]
    return head if ("/" in head or head.endswith(".png")) else None


# ---- executors -----------------------------------------------------------------------------


class WorkerLost(Exception):
    """A task's worker process died before it returned."""


class WorkerMismatch(LabelError):
    """A worker runs another labeler (version or config defaults) than the client."""


class BadInput(LabelError):
    """An unreadable input (a capture file, a session's journal or background frames):
    with skip_bad it is reported and the rest is labeled; without, it stops the run."""


@contextlib.contextmanager
def _thread_env() -> Iterator[None]:
    """THREAD_ENV in this process's environment while worker processes may be spawned; the
    whole environment is put back afterwards (a Dask nanny also writes its pre-spawn
    variables, MALLOC_TRIM_THRESHOLD_ and PYTHONHASHSEED, into its parent's environment)."""
    saved = dict(os.environ)
    os.environ.update(THREAD_ENV)
    try:
        yield
    finally:
        for k in set(os.environ) - set(saved):
            os.environ.pop(k, None)
        os.environ.update(saved)


def local_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


class ProcessPool:
    """Local worker processes (spawn). A worker that dies breaks the whole pool (Python's
    ProcessPoolExecutor fails every pending future); the pool is then replaced and the
    driver resubmits what did not finish."""

    kind = "processes"

    def __init__(self, workers: int):
        self.workers = workers
        self.restarts = 0
        self._ctx = multiprocessing.get_context("spawn")
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            self.workers, mp_context=self._ctx, initializer=_pool_worker_init
        )

    def _replace(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = self._new_pool()
        self.restarts += 1

    def submit(self, fn: Callable[[Any], Any], arg: Any, done: Callable[[Any], None]) -> Any:
        try:
            fut = self._pool.submit(fn, arg)
        except BrokenProcessPool:
            self._replace()
            fut = self._pool.submit(fn, arg)
        fut.generation = self.restarts  # type: ignore[attr-defined]
        fut.add_done_callback(done)
        return fut

    def result(self, fut: Any) -> Any:
        try:
            return fut.result()
        except BrokenProcessPool as e:
            if fut.generation == self.restarts:  # the current pool broke: replace it once
                self._replace()
            raise WorkerLost(str(e) or "a worker process of the pool died") from None

    def cancel(self, futures: list[Any]) -> None:
        """Drop the queued batches and wait for the running ones (a second or so): no
        worker may go on writing into the run after relabel returns."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """A distributed Client: to a running scheduler (address), or to a LocalCluster of
    `workers` single-threaded worker processes started for this run. The scheduler
    reschedules the tasks of a worker that died (up to distributed.scheduler.allowed-failures
    times, then KilledWorker)."""

    kind = "dask"

    def __init__(self, address: str | None = None, workers: int | None = None):
        import logging

        from distributed import Client, LocalCluster

        self.cluster = None
        self.restarts = 0
        if address is None:
            import dask

            self.kind = "dask-local-cluster"
            # the worker's statistical profiler samples the task's stack every 10 ms (it
            # needs the GIL): 4-6% of the CPU per frame here, for a dashboard nobody reads;
            # the event-loop tick, system and memory monitors wake every worker 50+ times a
            # second: slower ticks give the labeling thread that CPU back (measured once on
            # 600 frames: 44.2 -> 42.6 ms CPU per frame)
            quiet = {
                "distributed.worker.profile.enabled": False,
                "distributed.admin.tick.interval": "1000ms",
                "distributed.admin.system-monitor.interval": "5000ms",
                "distributed.worker.memory.monitor-interval": "1000ms",
            }
            with dask.config.set(quiet):
                self.cluster = LocalCluster(
                    n_workers=workers or local_cpus(),
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    silence_logs=logging.ERROR,
                    env=dict(THREAD_ENV),
                )
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(address, timeout="15s")
            except (OSError, TimeoutError) as e:
                raise LabelError(
                    f"could not reach a Dask scheduler at {address} ({e}); start one with "
                    "`dask scheduler` and workers with `dask worker ADDRESS`"
                ) from None
        info = self.client.scheduler_info()
        self.workers = sum(int(w.get("nthreads", 1)) for w in info["workers"].values())
        if self.workers == 0:
            self.client.wait_for_workers(1, timeout=60)
            info = self.client.scheduler_info()
            self.workers = sum(int(w.get("nthreads", 1)) for w in info["workers"].values())

    def submit(self, fn: Callable[[Any], Any], arg: Any, done: Callable[[Any], None]) -> Any:
        fut = self.client.submit(fn, arg, pure=False)
        fut.add_done_callback(done)
        return fut

    def result(self, fut: Any) -> Any:
        from distributed import KilledWorker

        try:
            return fut.result()
        except KilledWorker as e:
            raise LabelError(
                f"a task killed {MAX_ATTEMPTS} Dask workers in a row ({e}); the frames it "
                "held are listed in the worker logs"
            ) from None

    def cancel(self, futures: list[Any]) -> None:
        """Cancel the tasks not yet done. A batch already running on a worker of an external
        cluster still finishes (Dask cannot interrupt it); its labels are whole (atomic)."""
        with contextlib.suppress(Exception):
            self.client.cancel(futures)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()


# ---- progress ------------------------------------------------------------------------------


@dataclass
class Counts:
    total: int = 0  # object frames in all sessions
    labeled: int = 0
    skipped: int = 0  # current before this run
    recovered: int = 0  # labeled by a worker that died, found current on retry
    rejected: int = 0
    bad: int = 0
    started: float = field(default_factory=time.perf_counter)
    first_batch_sent: float | None = None

    @property
    def finished(self) -> int:
        return self.labeled + self.skipped + self.recovered + self.bad

    def fps(self) -> float:
        if self.first_batch_sent is None:
            return 0.0
        dt = time.perf_counter() - self.first_batch_sent
        return (self.labeled + self.recovered) / dt if dt > 0 else 0.0

    def eta_s(self) -> float | None:
        f = self.fps()
        return (self.total - self.finished) / f if f > 0 else None


class NoProgress:
    """Progress callbacks of relabel (all optional to override)."""

    def start(self, counts: Counts, executor: str, workers: int) -> None: ...
    def prepared(self, prepared: Prepared, counts: Counts) -> None: ...
    def batch_done(self, result: BatchResult, counts: Counts) -> None: ...
    def tick(self, counts: Counts) -> None: ...
    def stop(self, counts: Counts) -> None: ...


class RichRelabelProgress(NoProgress):
    """A Rich bar over all frames: frames/s, ETA, rejected and bad so far."""

    def __init__(self, console: Any = None):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        self.progress = Progress(
            TextColumn("[bold]relabel[/] {task.fields[where]}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[fps]} frames/s  ETA {task.fields[eta]}"),
            TextColumn(
                "rejected [yellow]{task.fields[rejected]}[/]  bad [red]{task.fields[bad]}[/]"
            ),
            console=console,
            refresh_per_second=4,
        )
        self.task: Any = None

    def start(self, counts: Counts, executor: str, workers: int) -> None:
        self.progress.start()
        self.task = self.progress.add_task(
            "relabel",
            total=counts.total,
            where=f"({executor}, {workers} workers)",
            fps="-",
            eta="-",
            rejected=0,
            bad=0,
        )

    def _update(self, counts: Counts) -> None:
        eta = counts.eta_s()
        self.progress.update(
            self.task,
            completed=counts.finished,
            fps=f"{counts.fps():.1f}" if counts.first_batch_sent else "-",
            eta="-" if eta is None else time.strftime("%H:%M:%S", time.gmtime(eta)),
            rejected=counts.rejected,
            bad=counts.bad,
        )

    def prepared(self, prepared: Prepared, counts: Counts) -> None:
        self._update(counts)

    def batch_done(self, result: BatchResult, counts: Counts) -> None:
        self._update(counts)

    def tick(self, counts: Counts) -> None:
        self._update(counts)

    def stop(self, counts: Counts) -> None:
        self._update(counts)
        self.progress.stop()


# ---- the summary ---------------------------------------------------------------------------


@dataclass
class Summary:
    run: str
    config_hash: str
    executor: str
    workers: int
    sessions: int
    frames: int
    labeled: int
    skipped: int
    recovered: int
    accepted: int
    rejected: int
    rejected_reasons: dict[str, int]
    bad: list[dict[str, Any]]
    retried_batches: int
    wall_s: float
    fps: float  # (labeled + recovered) / wall_s, start-up and model loading included
    prepare_s: float  # until every session was prepared (models loaded, runs scanned)
    label_s: float  # from the first batch sent to the last batch back
    label_fps: float  # frames / label_s: the steady rate, without the start-up
    cpu_ms_per_frame: float  # worker CPU time per labeled frame (load-independent cost)
    worker_memory: dict[str, dict[str, Any]]
    per_session: dict[str, dict[str, int]]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _reason_key(reason: str | None) -> str:
    """Group rejection reasons that differ only in their numbers."""
    return re.sub(r"-?\d+(\.\d+)?", "#", reason or "rejected (no reason given)")


def print_summary(summary: Summary, console: Any = None) -> None:
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    t = Table(
        title=f"relabel run {summary.run!r}: {summary.sessions} session(s)", show_header=False
    )
    t.add_column("", style="bold")
    t.add_column("")
    t.add_row("frames", str(summary.frames))
    t.add_row(
        "labeled", f"{summary.labeled} ({summary.accepted} accepted, {summary.rejected} rejected)"
    )
    if summary.recovered:
        t.add_row("recovered", f"{summary.recovered} (labeled by a worker that died)")
    t.add_row("skipped (already current)", str(summary.skipped))
    t.add_row("bad inputs", str(len(summary.bad)))
    t.add_row("wall time", f"{summary.wall_s:.1f} s")
    t.add_row("frames/s", f"{summary.fps:.2f} ({summary.executor}, {summary.workers} workers)")
    if summary.retried_batches:
        t.add_row("batches retried", f"{summary.retried_batches} (a worker died)")
    console.print(t)
    for reason, n in sorted(summary.rejected_reasons.items(), key=lambda kv: -kv[1])[:10]:
        console.print(f"  [yellow]rejected[/] {n:5d}  {reason}", highlight=False)
    for b in summary.bad[:20]:
        console.print(
            f"  [red]bad input[/] {b.get('file') or b.get('session')}: {b['error']}",
            highlight=False,
        )
    if len(summary.bad) > 20:
        console.print(f"  ... and {len(summary.bad) - 20} more in {SUMMARY_JSON}")
    where = next(iter(summary.per_session), None)
    if where is not None:
        more = f" (and in each of the {summary.sessions} sessions)" if summary.sessions > 1 else ""
        console.print(f"summary: {Path(where) / 'labels' / summary.run / SUMMARY_JSON}{more}")


# ---- the driver ----------------------------------------------------------------------------


def default_run_name(config: LabelerConfig) -> str:
    """Deterministic, so that the same command resumes the same run: version + config hash."""
    return f"relabel-{LABELER_VERSION}-{config_hash(config)[:8]}"


def _check_run_name(run: str) -> None:
    if not _RUN_NAME.match(run):
        raise LabelError(
            f"expected a run name of letters, digits, '.', '_' or '-' (a folder name), got {run!r}"
        )


def _resolve_config(config: LabelerConfig | Path | str | None) -> LabelerConfig:
    if isinstance(config, LabelerConfig):
        return config
    return load_config(None if config is None else Path(config))


def sweep_partial(run_dir: Path) -> int:
    """Remove the temp files (datasets.atomic: .NAME.tmp-PID) a killed writer left in a
    labels run folder; return how many. Only inside run_dir."""
    n = 0
    if run_dir.is_dir():
        for p in run_dir.rglob(".*.tmp-*"):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                n += 1
    return n


class _RunLock:
    """An exclusive flock on <session>/labels/<run>/.relabel.lock for the whole relabel."""

    def __init__(self, run_dir: Path):
        import fcntl

        self.created = not run_dir.exists()
        run_dir.mkdir(parents=True, exist_ok=True)
        self.path = run_dir / LOCK_FILE
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            raise LabelError(
                f"{run_dir}: another relabel is writing this run (it holds {LOCK_FILE}); wait "
                "for it or choose another --run"
            ) from None
        os.write(self.fd, f"{socket.gethostname()} {os.getpid()}\n".encode())

    def release(self) -> None:
        """Unlock; a run folder this relabel created and left empty (it failed before the
        first label) is removed again."""
        with contextlib.suppress(OSError):
            self.path.unlink()
        os.close(self.fd)
        if self.created:
            with contextlib.suppress(OSError):
                self.path.parent.rmdir()  # only when empty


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
    _check_run_name(run)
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
            bad.append({"session": str(path), "file": _named_file(str(e)), "error": str(e)})
            continue
        sessions.append(s)
        n = len(s.object_captures())
        counts.total += n
        per_session[str(s.path)] = {"frames": n, "labeled": 0, "skipped": 0, "recovered": 0,
                                    "rejected": 0, "bad": 0}  # fmt: skip
    t0 = time.perf_counter()
    locks: list[_RunLock] = []
    with _thread_env():
        executor: ProcessPool | DaskExecutor
        if scheduler or local_cluster:
            executor = DaskExecutor(scheduler, workers)
        else:
            executor = ProcessPool(workers or local_cpus())
        try:
            for s in sessions:
                locks.append(_RunLock(s.labels_root() / run))
            for s in sessions:
                sweep_partial(s.labels_root() / run)
            summary = _drive(
                executor, t0, sessions, run, cfg, chash, skip_bad, progress, batch_size,
                counts, bad, per_session,
            )  # fmt: skip
            for s in sessions:
                sweep_partial(s.labels_root() / run)
                out = {**summary.to_json(), "this_session": per_session[str(s.path)]}
                atomic_write_json(s.labels_root() / run / SUMMARY_JSON, out)
            return summary
        finally:
            executor.close()
            for lock in locks:
                lock.release()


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
    cfg_dict = cfg.to_dict()
    reasons: Counter[str] = Counter()
    accepted = 0
    retried = 0
    prepare_done: float | None = None
    last_batch: float | None = None
    cpu_s = 0.0
    memory: dict[str, dict[str, Any]] = {}
    done_q: queue.SimpleQueue[Any] = queue.SimpleQueue()
    pending: dict[Any, _Task] = {}

    def submit(task: _Task) -> None:
        pending[executor.submit(task.fn, task.arg, done_q.put)] = task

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
        while pending:
            try:
                fut = done_q.get(timeout=0.25)
            except queue.Empty:
                progress.tick(counts)
                continue
            task = pending.pop(fut)
            try:
                value = executor.result(fut)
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
                    bad.append({"session": task.session, "file": _named_file(str(e)),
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
                # frames of one viewpoint together: a batch decodes each background once
                todo = sorted(value.todo, key=lambda k: (k[1], k[0]))
                for i in range(0, len(todo), batch_size):
                    frames = tuple(tuple(k) for k in todo[i : i + batch_size])
                    b = Batch(job, frames, skip_bad, i // batch_size)  # type: ignore[arg-type]
                    submit(_Task(label_batch, b, task.session, len(frames)))
                    if counts.first_batch_sent is None:
                        counts.first_batch_sent = time.perf_counter()
                progress.prepared(value, counts)
                continue
            last_batch = time.perf_counter()
            cpu_s += value.cpu_s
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
                    reasons[_reason_key(o.reason)] += 1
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
        worker_memory=memory,
        per_session=per_session,
    )


def read_summary(session: Path, run: str) -> dict[str, Any]:
    """relabel-summary.json of a session's run."""
    p = Path(session) / "labels" / run / SUMMARY_JSON
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise LabelError(f"{p}: no relabel summary (was the run relabeled?)") from None
