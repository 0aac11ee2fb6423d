"""Where relabel tasks run: a local process pool (the default) or a Dask client.

Why a ProcessPoolExecutor (spawn) by default rather than a LocalCluster: the same throughput
(see `robolabel bench relabel`) with less around it: no scheduler, no nanny processes, no
ports or worker folders, about a second less start-up. `spawn` (not fork) because the parent
has already initialised OpenMP, Open3D and OpenCV thread pools, which a forked child inherits
broken. Both have submit(fn, arg, done, worker) / result(fut) / worker_of(fut) / cancel /
close and `depth`, the tasks the driver keeps in flight per worker; a dead worker shows as
WorkerLost (pool) or is rescheduled by Dask itself.
"""

from __future__ import annotations

import contextlib
import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from labeler.batch.worker_env import THREAD_ENV, local_cpus, pool_worker_init
from labeler.errors import LabelError

MAX_ATTEMPTS = 3  # a batch whose worker died this many times fails the run


class WorkerLost(Exception):
    """A task's worker process died before it returned."""


class ProcessPool:
    """Local worker processes (spawn). A worker that dies breaks the whole pool (Python's
    ProcessPoolExecutor fails every pending future); the pool is then replaced and the
    driver resubmits what did not finish."""

    kind = "processes"
    # one task per worker in flight: a worker asks for its next task the moment it is free
    # (about 1 ms), and the worker that just finished is then the one that takes it
    depth = 1

    def __init__(self, workers: int):
        self.workers = workers
        self.restarts = 0
        self._ctx = multiprocessing.get_context("spawn")
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, mp_context=self._ctx, initializer=pool_worker_init)

    def _replace(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = self._new_pool()
        self.restarts += 1

    def submit(
        self,
        fn: Callable[[Any], Any],
        arg: Any,
        done: Callable[[Any], None],
        worker: str | None = None,
    ) -> Any:
        """worker: ignored (a pool's free worker takes the task)."""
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

    def worker_of(self, fut: Any) -> str | None:
        return None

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
    # two tasks per worker in flight: the next one waits on the worker, so the worker does
    # not idle through the round trip of a result and a new task via the scheduler (16 ms
    # a task on a LocalCluster here, against 1 ms for the pool)
    depth = 2

    def __init__(self, address: str | None = None, workers: int | None = None):
        import logging

        from distributed import Client, LocalCluster

        self.cluster = None
        self.restarts = 0
        self._ran_on: dict[str, str] = {}
        if address is None:
            import dask

            self.kind = "dask-local-cluster"
            # the worker's statistical profiler samples the task's stack every 10 ms (it
            # needs the GIL): 4-6% of the CPU per frame here, for a dashboard nobody reads;
            # the event-loop tick, system and memory monitors wake every worker 50+ times a
            # second: slower ticks give the labeling thread that CPU back (measured once on
            # 600 frames: 44.2 -> 42.6 ms CPU per frame); no work stealing: the driver
            # balances the workers itself (a free slot takes the next batch), and a stolen
            # batch lands on a worker without its session's model decoded
            quiet = {
                "distributed.scheduler.work-stealing": False,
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

    def submit(
        self,
        fn: Callable[[Any], Any],
        arg: Any,
        done: Callable[[Any], None],
        worker: str | None = None,
    ) -> Any:
        """worker: the address of the worker that should run the task (the one that holds the
        session's model decoded: worker_of its last task); another takes it if that one is
        gone, or (on a scheduler that steals work, not this class's LocalCluster) is busy."""
        pin = {} if worker is None else {"workers": [worker], "allow_other_workers": True}
        fut = self.client.submit(_on_worker, fn, arg, pure=False, **pin)
        fut.add_done_callback(done)
        return fut

    def result(self, fut: Any) -> Any:
        from distributed import KilledWorker

        try:
            address, value = fut.result()
        except KilledWorker as e:
            raise LabelError(
                f"a task killed {MAX_ATTEMPTS} Dask workers in a row ({e}); the frames it "
                "held are listed in the worker logs"
            ) from None
        self._ran_on[fut.key] = address
        return value

    def worker_of(self, fut: Any) -> str | None:
        """The address of the worker that ran a task whose result was taken."""
        return self._ran_on.pop(fut.key, None)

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


def _on_worker(fn: Callable[[Any], Any], arg: Any) -> tuple[str, Any]:
    """Run a task on a Dask worker: (the worker's address, fn(arg))."""
    from distributed import get_worker

    return get_worker().address, fn(arg)
