"""The robolabel command line: one root Typer app that mounts each package's cli.py.

Each package's cli.py exposes `app` (its commands, merged at the top level), optionally
`bench` (commands merged under `robolabel bench`) and `config_sections()` (the config
dataclasses `robolabel config show` prints). Errors of our packages become one red line
and exit code 1, never a traceback.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import json
import shutil
from collections import Counter
from pathlib import Path
from typing import Annotated, Any

import click
import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from typer.core import TyperGroup

from calibration.errors import CalibrationError
from datasets.errors import SessionError
from labeler.errors import LabelError
from robot_io.errors import RobotIOError
from training.errors import TrainingError

PACKAGE_CLIS = (
    "robot_io.cli",
    "calibration.cli",
    "collector.cli",
    "labeler.cli",
    "datasets.cli",
    "training.cli",
    "benchmarks.cli",
)
OUR_ERRORS = (RobotIOError, CalibrationError, SessionError, LabelError, TrainingError)
err_console = Console(stderr=True, highlight=False)


def reflowed(help_text: str) -> str:
    """A command's help with the line breaks inside its paragraphs joined, but before an
    "Example" line: Typer's Rich help keeps a docstring's own breaks and wraps its lines
    again at the terminal's width, so that a paragraph of 90-column lines read ragged at 80."""
    paragraphs = inspect.cleandoc(help_text).split("\n\n")
    out = []
    for paragraph in paragraphs:
        lines = paragraph.split("\n")
        text = lines[0]
        for line in lines[1:]:
            text += ("\n" if line.startswith("Example") else " ") + line.strip()
        out.append(text)
    return "\n\n".join(out)


def _reflow_tree(command: click.Command) -> None:
    if command.help:
        command.help = reflowed(command.help)
    for sub in getattr(command, "commands", {}).values():
        _reflow_tree(sub)


class _Group(TyperGroup):
    """Root group: every command's help reflowed (`reflowed`); our packages' errors become
    one red line and a non-zero exit."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        for command in self.commands.values():
            _reflow_tree(command)

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except OUR_ERRORS as e:
            err_console.print(
                f"[bold red]error:[/] {escape(str(e))}", markup=True, soft_wrap=True, emoji=False
            )
            raise typer.Exit(code=1) from None
        except KeyboardInterrupt:
            err_console.print("[yellow]interrupted; `--resume` continues where this stopped[/]")
            raise typer.Exit(code=130) from None


app = typer.Typer(
    cls=_Group,
    no_args_is_help=True,
    rich_markup_mode="rich",
    help=(
        "Let a robot label its own training data: collect RGB-D sessions over a viewpoint "
        "grid (empty workcell, then one placed object per round), label every frame with "
        "fused 2D + 3D masks, and export training shards.\n\n"
        "Start with [bold]robolabel demo --out demo-out[/]: a simulated session, no hardware."
    ),
)
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks that print measured figures.")
config_app = typer.Typer(no_args_is_help=True, help="Show the configuration and its defaults.")

_modules = [importlib.import_module(name) for name in PACKAGE_CLIS]
for _mod in _modules:
    if hasattr(_mod, "app"):
        app.add_typer(_mod.app)
    if hasattr(_mod, "bench"):
        bench_app.add_typer(_mod.bench)
app.add_typer(bench_app, name="bench")
app.add_typer(config_app, name="config")


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple | list):
        return [_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _toml(value: Any) -> str:
    """A TOML value (inline tables for nested sections) of a plain JSON-like value."""
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    return json.dumps(value)


def all_config_sections() -> dict[str, Any]:
    sections: dict[str, Any] = {}
    for mod in _modules:
        if hasattr(mod, "config_sections"):
            sections.update(mod.config_sections())
    return sections


@config_app.command("show")
def config_show(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of TOML.")] = False,
) -> None:
    """Print every config section with its defaults (copy it into a file to change one)."""
    sections = {name: _plain(cfg) for name, cfg in all_config_sections().items()}
    if as_json:
        typer.echo(json.dumps(sections, indent=2))
        return
    for name, values in sections.items():
        typer.echo(f"[{name}]")
        for key, value in values.items():
            if value is None:
                typer.echo(f"# {key} = (unset)")
            else:
                typer.echo(f"{key} = {_toml(value)}")
        typer.echo("")


DEMO_OBJECTS = "crayola_box,envelope,water_bottle,cloth"


@app.command("demo")
def demo(
    out: Annotated[Path, typer.Option(help="Folder for the demo's session and outputs.")] = Path(
        "demo-out"
    ),
    objects: Annotated[str, typer.Option(help="Comma-separated objects to place.")] = DEMO_OBJECTS,
    rounds: Annotated[int, typer.Option(help="Rounds per object.")] = 2,
    seed: Annotated[int, typer.Option(help="Simulator seed.")] = 0,
    force: Annotated[
        bool, typer.Option("--force", help="Replace the output of an earlier demo in --out.")
    ] = False,
) -> None:
    """Run the whole pipeline on the simulator, no hardware needed.

    Collects a shelf-bin session (background pass + rounds), labels it, exports HDF5 shards,
    writes the review report, and prints where everything is."""
    from rich.console import Console

    from collector.progress import RichProgress
    from collector.runner import CollectConfig, collect

    console = Console()
    marker = out / ".robolabel-demo"
    if out.exists() and any(out.iterdir()):
        if not (force and marker.exists()):
            hint = "pass --force to replace it" if marker.exists() else "choose another --out"
            raise SessionError(f"{out} already holds files; {hint}")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text("written by `robolabel demo`; --force may replace this folder\n")
    session_dir = out / "session"
    cfg = CollectConfig(
        objects=[o.strip() for o in objects.split(",") if o.strip()],
        rounds=rounds,
        auto_place=True,
        seed=seed,
    )
    console.rule("1/4 collect (simulated UR5e + RGB-D camera, shelf bin)")
    session = collect(cfg, session_dir, progress=RichProgress(console))

    console.rule("2/4 label (fused 2D + 3D masks, quality score)")
    from labeler.run import label_session

    with console.status("labeling ...") as status:
        labels = label_session(
            session.path,
            run="demo",
            on_frame=lambda r, i, n: status.update(
                f"labeling {i}/{n} ({r.pass_name} view-{r.view:02d})"
            ),
        )
    why = Counter(str(r.reason).split(": ")[-1] for r in labels.rejected)  # drop the figures
    console.print(f"{labels.accepted} of {len(labels.results)} frames accepted")
    for reason, n in why.most_common():
        console.print(f"  rejected {n}: {reason}")

    console.rule("3/4 export (HDF5 shards, split by round)")
    from datasets.exporters import export
    from datasets.exporters.base import ExportOptions, parse_split

    shards = export(
        [session.path],
        "hdf5",
        out / "shards",
        ExportOptions(run="demo", split=parse_split("train=0.75,val=0.25")),
    )

    console.rule("4/4 review (static HTML report)")
    from datasets.review import build_report, summary_line

    report = build_report(session.path, out / "review", run="demo")
    console.print(summary_line(report))

    console.rule("where to look")
    rows = {
        "session (captures, journal, gt masks)": session.path,
        "labels run (mask.png, confidence.png, label.json)": labels.run_dir,
        "mask overlays (one sheet per round)": labels.overlays,
        f"training shards ({shards.frames} frames, index.json)": shards.out,
        "review report: open in a browser": report,
    }
    for what, where in rows.items():
        console.print(f"[bold]{what}[/]\n    {where}", soft_wrap=True)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
