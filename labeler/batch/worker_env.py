"""The environment of a relabel worker process: one compute thread, glibc malloc reuse.

Worker threads: OMP/OpenBLAS/MKL thread counts must be 1 before numpy loads in the worker,
and a spawned worker re-imports the parent's main module before any initializer runs, so
the variables are set in the parent's environment while the pool lives (`thread_env`; its
own libraries are loaded already and ignore them); the initializer then sets OpenCV to one
thread and ignores SIGINT (the parent shuts the pool down). Dask's nanny sets the same
variables before it spawns a worker (distributed.nanny.pre-spawn-environ), and both paths
call `limit_threads()` in the task itself. The nanny also sets MALLOC_TRIM_THRESHOLD_, which
costs this workload 30% more CPU per frame (see `_restore_malloc_reuse`); the task undoes
that in the worker, so a LocalCluster or any `dask worker` runs at the pool's speed.
"""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Iterator

from datasets.malloc import MALLOC_ENV, reuse_freed_buffers

THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
}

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


def _restore_malloc_reuse() -> bool:
    """Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536 (to hand freed memory
    back to the OS), which turns glibc's dynamic mmap threshold off: every image-sized
    array of every frame became a fresh mmap with its page faults, +30% CPU per frame here.
    When one is set, pin the thresholds where the dynamic tuning ends (datasets.malloc).
    Without one, glibc's own tuning is left alone (pinned in every worker, a relabel's CPU
    per frame did not change beyond the machine's noise)."""
    if not any(k in os.environ for k in MALLOC_ENV):
        return False
    return reuse_freed_buffers()


def pool_worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    limit_threads()


@contextlib.contextmanager
def thread_env() -> Iterator[None]:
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
