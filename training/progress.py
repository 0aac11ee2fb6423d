"""Progress of a training run: a Rich bar (epoch, loss, frames/s) on stderr, or nothing."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


class NoProgress:
    def loading(self, done: int, total: int) -> None: ...
    def start(self, total_steps: int, done_steps: int, epochs: int) -> None: ...
    def step(self, epoch: int, loss: float, frames_per_s: float) -> None: ...
    def epoch_done(self, record: dict[str, Any]) -> None: ...
    def stop(self) -> None: ...


class RichProgress(NoProgress):
    """One bar over all steps: epoch, running loss, frames/s; a line per finished epoch."""

    def __init__(self, console: Console | None = None):
        self.console = console or Console(stderr=True)
        self.progress = Progress(
            TextColumn("[bold]{task.description}[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]:.4f}  {task.fields[fps]:.1f} frames/s"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self.console,
        )
        self.task: Any = None
        self.epochs = 0

    def loading(self, done: int, total: int) -> None:
        if self.task is None:
            self.progress.start()
            self.task = self.progress.add_task("reading shards", total=total, loss=0.0, fps=0.0)
        self.progress.update(self.task, completed=done)

    def start(self, total_steps: int, done_steps: int, epochs: int) -> None:
        if self.task is None:
            self.progress.start()
        else:
            self.progress.remove_task(self.task)
        self.epochs = epochs
        self.task = self.progress.add_task(
            "train", total=total_steps, completed=done_steps, loss=0.0, fps=0.0
        )

    def step(self, epoch: int, loss: float, frames_per_s: float) -> None:
        self.progress.update(
            self.task, advance=1, description=f"epoch {epoch + 1}/{self.epochs}", loss=loss,
            fps=frames_per_s,
        )  # fmt: skip

    def epoch_done(self, record: dict[str, Any]) -> None:
        self.progress.console.print(
            f"epoch {record['epoch'] + 1}: loss {record['loss']:.4f}, "
            f"{record['frames_per_s']:.1f} frames/s, {record['seconds']:.1f} s "
            f"({record['cpu_seconds']:.1f} s CPU); checkpoint written"
        )

    def stop(self) -> None:
        self.progress.stop()
