"""Progress reporting for a session: a Rich display, or nothing (tests, benchmarks)."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn


class NoProgress:
    def start(self, total: int, done: int) -> None: ...
    def pass_started(self, pass_name: str, objects: list[str]) -> None: ...
    def captured(self, pass_name: str, view: int, robot_s: float, capture_s: float) -> None: ...
    def stop(self) -> None: ...


class RichProgress(NoProgress):
    """One bar over all captures; its text shows pass, viewpoint, robot vs capture time."""

    def __init__(self, console: Console | None = None):
        self.progress = Progress(
            TextColumn("[bold]{task.fields[pass_name]}[/] view {task.fields[view]}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("robot {task.fields[robot_s]:.1f}s  capture {task.fields[capture_s]:.1f}s"),
            TimeElapsedColumn(),
            console=console,
        )
        self.robot_s = 0.0
        self.capture_s = 0.0

    def start(self, total: int, done: int) -> None:
        self.progress.start()
        self.task = self.progress.add_task(
            "collect",
            total=total,
            completed=done,
            pass_name="",
            view="-",
            robot_s=0.0,
            capture_s=0.0,
        )

    def pass_started(self, pass_name: str, objects: list[str]) -> None:
        label = pass_name if not objects else f"{pass_name} ({', '.join(objects)})"
        self.progress.update(self.task, pass_name=label)

    def captured(self, pass_name: str, view: int, robot_s: float, capture_s: float) -> None:
        self.robot_s += robot_s
        self.capture_s += capture_s
        self.progress.update(
            self.task, advance=1, view=f"{view:02d}", robot_s=self.robot_s, capture_s=self.capture_s
        )

    def stop(self) -> None:
        self.progress.stop()
