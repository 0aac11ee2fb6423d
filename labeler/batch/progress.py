"""Progress of a relabel: the counts so far, and the callbacks (none, or a Rich bar)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from labeler.batch.tasks import BatchResult, Prepared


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
    # the round consensus, after the batches: a task per round
    def rounds_start(self, total: int) -> None: ...
    def round_done(self, finished: int) -> None: ...
    def rounds_stop(self) -> None: ...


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

    def rounds_start(self, total: int) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self.rounds = Progress(
            TextColumn("[bold]round consensus[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("rounds  ETA"),
            TimeRemainingColumn(),
            console=self.progress.console,
            refresh_per_second=4,
        )
        self.rounds.start()
        self.rounds_task = self.rounds.add_task("rounds", total=total)

    def round_done(self, finished: int) -> None:
        self.rounds.update(self.rounds_task, completed=finished)

    def rounds_stop(self) -> None:
        self.rounds.stop()
