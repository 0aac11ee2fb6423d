"""The outcome of a relabel: the Summary, its printout, and relabel-summary.json."""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from labeler.errors import LabelError

SUMMARY_JSON = "relabel-summary.json"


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
    wall_s: float  # the whole relabel: start-up, model loading, batches, round consensus
    fps: float  # (labeled + recovered) / wall_s
    prepare_s: float  # until every session was prepared (models loaded, runs scanned)
    label_s: float  # from the first batch sent to the last batch back
    label_fps: float  # frames / label_s: the steady rate, without the start-up
    cpu_ms_per_frame: float  # worker CPU time per labeled frame (load-independent cost)
    # where a worker's time goes, ms per labeled frame: read, label, write (the batch's
    # commit included), other (the rest of the batch task); wall and CPU time
    stages_ms: dict[str, float]
    stages_cpu_ms: dict[str, float]
    worker_memory: dict[str, dict[str, Any]]
    per_session: dict[str, dict[str, int]]
    # per session: the rounds fused (in the batches and after them), their workers' time
    consensus: dict[str, Any] = field(default_factory=dict)
    # the consensus phase after the batches (a task per round no batch fused): wall s
    consensus_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def reason_key(reason: str | None) -> str:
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
    fused = sum(c.get("rounds", 0) for c in summary.consensus.values())
    if fused:
        t.add_row("rounds fused (round consensus)", str(fused))
    t.add_row("wall time", f"{summary.wall_s:.1f} s")
    if summary.consensus_s:
        t.add_row("of it, rounds fused after the batches", f"{summary.consensus_s:.1f} s")
    t.add_row("frames/s", f"{summary.fps:.2f} ({summary.executor}, {summary.workers} workers)")
    if summary.stages_ms:
        st = summary.stages_ms
        cpu = summary.stages_cpu_ms
        t.add_row(
            "ms per frame (wall / CPU)",
            ", ".join(f"{k} {st[k]:.1f}/{cpu.get(k, 0.0):.1f}" for k in st),
        )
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


def read_summary(session: Path, run: str) -> dict[str, Any]:
    """relabel-summary.json of a session's run."""
    p = Path(session) / "labels" / run / SUMMARY_JSON
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise LabelError(f"{p}: no relabel summary (was the run relabeled?)") from None
