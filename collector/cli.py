"""Command line of collector: `robolabel collect` (new session or --resume)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from collector.config import CollectConfig, load_config_file
from collector.progress import RichProgress

app = typer.Typer()
console = Console()


def _ask(message: str) -> str:
    return typer.prompt(message, default="", show_default=False, prompt_suffix=" ")


def _say(message: str) -> None:
    console.print(message, markup=False, highlight=False)


def _split(value: str | None) -> list[str]:
    return [v.strip() for v in (value or "").split(",") if v.strip()]


@app.command("collect")
def collect_cmd(
    out: Annotated[Path | None, typer.Option(help="New session folder to write.")] = None,
    resume: Annotated[
        Path | None,
        typer.Option(help="Continue this interrupted session at its first missing capture."),
    ] = None,
    objects: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated object names, one round set each (`robolabel sim objects`)."
        ),
    ] = None,
    rounds: Annotated[
        int | None, typer.Option(help="Object rounds per object (re-arranged each round).")
    ] = None,
    workcell: Annotated[str | None, typer.Option(help="shelf_bin or tote.")] = None,
    grid: Annotated[
        str | None,
        typer.Option(
            help="Viewpoint subset: full, five, center (shelf); full, ten, two (tote); or ids '0,7'."
        ),
    ] = None,
    robot: Annotated[str | None, typer.Option(help="Arm backend: sim or ur.")] = None,
    robot_host: Annotated[
        str | None, typer.Option(help="UR controller address (with --robot ur).")
    ] = None,
    camera: Annotated[
        str | None, typer.Option(help="Camera backend: sim, realsense or openni2.")
    ] = None,
    camera_file: Annotated[
        Path | None,
        typer.Option(help="Play back a recording (.bag/.db3 for realsense, .oni for openni2)."),
    ] = None,
    serial: Annotated[str | None, typer.Option(help="RealSense serial number to open.")] = None,
    uri: Annotated[str | None, typer.Option(help="OpenNI2 device URI to open.")] = None,
    auto_place: Annotated[
        bool,
        typer.Option("--auto-place", help="Let the simulator place each object (sim camera only)."),
    ] = False,
    seed: Annotated[int | None, typer.Option(help="Seed for the simulator and placements.")] = None,
    hand_eye: Annotated[
        Path | None,
        typer.Option(help="Hand-eye file (robolabel calibrate hand-eye); needed on hardware."),
    ] = None,
    intrinsics: Annotated[
        Path | None,
        typer.Option(
            help="Camera file (robolabel calibrate intrinsics) instead of the camera's own."
        ),
    ] = None,
    workcell_pose: Annotated[
        Path | None,
        typer.Option(help="Workcell pose file (robolabel calibrate workcell --out)."),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(
            help="TOML file with \\[collect] (and \\[collect.checks], \\[collect.drift], "
            "\\[collect.faults]), \\[robot.*], \\[camera.*] (`robolabel config show`)."
        ),
    ] = None,
    inject: Annotated[
        str | None,
        typer.Option(
            help="Simulator faults: KIND=RATE per camera read (drop, stall, blur, black, "
            "nodepth), KIND@N at capture N (those, and disconnect, estop, enospc, kill, "
            "pause), shift@R=METERS (the workcell slides from round R). "
            "E.g. drop=0.05,stall=0.02,blur=0.02,disconnect@40,enospc@60,estop@80"
        ),
    ] = None,
    clutter: Annotated[
        bool,
        typer.Option(
            "--clutter",
            help="Add the objects one at a time without clearing the workcell (one round "
            "each; each round's background is the previous round): instance masks in clutter.",
        ),
    ] = False,
    operator_mistakes: Annotated[
        str | None,
        typer.Option(
            help="With --clutter --auto-place: rounds where the simulated operator also "
            "removes or moves an earlier object, e.g. remove@2,move@4 (the labeler rejects them)."
        ),
    ] = None,
    drift_every: Annotated[
        int | None,
        typer.Option(help="Re-capture background views after every N rounds (0: only at the end)."),
    ] = None,
) -> None:
    """Collect a session: background pass over the grid, then one pass per object round.

    Without --auto-place you are prompted to empty the workcell and to place each object.
    Every frame is checked (valid depth, exposure, blur, freshness, color/depth pairing,
    arm at rest) before it is journaled and re-captured when a check fails; a few
    background views are captured again at the end (and with --drift-every N after every N
    rounds) to measure whether the workcell moved. A camera that drops out is reconnected;
    Ctrl-C stops after the current capture.
    Example (no hardware): robolabel collect --objects crayola_box,envelope --auto-place --out s1

    With --clutter each object is added once to what is already there (stacked, leaning,
    touching); `robolabel label` then gives every object its own instance value.

    On hardware, give the calibration files (see `robolabel calibrate --help`): --hand-eye
    is required with --robot ur; session.json records every file used with its sha256.
    """
    from collector.runner import collect
    from collector.runner import resume as resume_session

    if resume is not None:
        robot_options = {"host": robot_host} if robot_host else {}
        session = resume_session(
            resume, ask=_ask, progress=RichProgress(console), robot_options=robot_options,
            say=_say,
        )  # fmt: skip
        console.print(
            f"[green]session complete:[/] {session.path} ({len(session.captures())} captures)"
        )
        return
    if out is None:
        raise typer.BadParameter(
            "give --out for a new session, or --resume SESSION", param_hint="--out"
        )
    cfg = load_config_file(config, robot, camera) if config else CollectConfig()
    for key, value in {
        "robot": robot,
        "camera": camera,
        "workcell": workcell,
        "grid": grid,
        "rounds": rounds,
        "seed": seed,
    }.items():
        if value is not None:
            setattr(cfg, key, value)
    if objects is not None:
        cfg.objects = _split(objects)
    cfg.auto_place = cfg.auto_place or auto_place
    cfg.clutter = cfg.clutter or clutter
    if operator_mistakes is not None:
        cfg.operator_mistakes = operator_mistakes
    if inject is not None:
        cfg.inject = inject
    if drift_every is not None:
        cfg.drift.every_rounds = drift_every
    if robot_host:
        cfg.robot_options["host"] = robot_host
    for key, value in {"hand_eye": hand_eye, "intrinsics": intrinsics,
                       "workcell_pose": workcell_pose}.items():  # fmt: skip
        if value is not None:
            setattr(cfg, key, str(value))
    for key, value in {"file": camera_file, "serial": serial, "uri": uri}.items():
        if value is not None:
            cfg.camera_options[key] = str(value)
    session = collect(cfg, out, ask=_ask, progress=RichProgress(console), say=_say)
    console.print(
        f"[green]session complete:[/] {session.path} ({len(session.captures())} captures)"
    )


def config_sections() -> dict[str, object]:
    return {"collect": CollectConfig()}
