"""Batch relabeling: many sessions into one labels run each, on local processes or on Dask.

    summary = relabel([Path("archive")], run="v2")                          # local processes
    summary = relabel([Path("archive")], run="v2", scheduler="tcp://head:8786")  # a cluster
    summary = relabel([Path("archive")], run="v2", local_cluster=True)      # a LocalCluster

The unit of work is a batch of frames of ONE session. Every executor runs the same two task
functions on its workers (labeler.batch.tasks):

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

One job per module: `tasks` (what runs on a worker), `worker_env` (threads and malloc of a
worker process), `executors` (process pool, Dask), `progress`, `summary`, `run_lock` (the
run folder's lock and temp-file sweep) and `driver` (`relabel`: submits, retries, counts).
"""

from labeler.batch.driver import DEFAULT_BATCH, default_run_name, relabel
from labeler.batch.progress import Counts, NoProgress, RichRelabelProgress
from labeler.batch.summary import SUMMARY_JSON, Summary, print_summary, read_summary
from labeler.batch.tasks import BadInput, WorkerMismatch

__all__ = [
    "DEFAULT_BATCH",
    "SUMMARY_JSON",
    "BadInput",
    "Counts",
    "NoProgress",
    "RichRelabelProgress",
    "Summary",
    "WorkerMismatch",
    "default_run_name",
    "print_summary",
    "read_summary",
    "relabel",
]
