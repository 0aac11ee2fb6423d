"""Command line of robot_io: the simulator's catalog and controller, devices, `bench sim`.

Only parses, calls the library and prints; library modules are imported inside commands.
"""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer()
sim_app = typer.Typer(
    no_args_is_help=True, help="The embedded simulator: objects, a UR controller."
)
app.add_typer(sim_app, name="sim")
bench = typer.Typer()
console = Console()


@sim_app.command("objects")
def sim_objects(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """List the simulator's object catalog: names to pass to `collect --objects`."""
    from robot_io.sim.objects import CATALOG

    rows = [spec.summary() for spec in CATALOG.values()]
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    table = Table("name", "categories", "size (mm)", "material", title="simulated objects")
    for r in rows:
        table.add_row(r["name"], ", ".join(r["categories"]), r["size_mm"], r["material"])
    console.print(table)


@sim_app.command("controller")
def sim_controller(
    host: Annotated[
        str, typer.Option(help="Address to listen on (loopback only by default).")
    ] = "127.0.0.1",
    frequency: Annotated[float, typer.Option(help="RTDE output rate in Hz.")] = 500.0,
) -> None:
    """Run a protocol-level UR controller (RTDE 30004, dashboard 29999, script 30003)
    backed by the simulated UR5e, so the real ur_rtde client can drive it. Ctrl-C stops."""
    from robot_io.sim.ur_controller import serve_forever

    console.print(f"simulated UR controller on {host} (RTDE 30004, dashboard 29999, script 30003)")
    serve_forever(host=host, frequency=frequency)


@app.command("devices")
def devices(
    robot_host: Annotated[
        list[str] | None, typer.Option("--robot-host", help="UR controller address(es) to probe.")
    ] = None,
) -> None:
    """List RealSense cameras, OpenNI2 devices and reachable UR controllers."""
    from robot_io.discovery import discover

    found = discover(robot_hosts=robot_host or [])
    notes = found.pop("notes", [])
    for kind, entries in found.items():
        if entries:
            for e in entries:
                console.print(f"[green]{kind}[/]: {e}")
        else:
            console.print(f"[yellow]{kind}[/]: none found")
    for note in notes:
        console.print(f"[dim]note[/]: {note}", highlight=False)


@bench.command("sim")
def bench_sim(
    frames: Annotated[int, typer.Option(help="Frames to render.")] = 30,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Cost of one simulated 640x480 RGB-D frame on one core.

    The render and the sensor model, and what each real-sensor condition adds to a whole
    read."""
    from robot_io.sim.bench import bench_sim_frames

    result = bench_sim_frames(frames=frames)
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    table = Table(
        "stage",
        "ms / frame",
        title=f"simulated frame, {result['width']}x{result['height']}, 1 core",
    )
    for stage, ms in result["ms_per_frame"].items():
        table.add_row(stage, f"{ms:.1f}")
    console.print(table)
    read = result["read"]
    table = Table(
        "condition", "read ms", "cpu ms", "extra ms", "extra cpu ms",
        title=f"SimCamera.read() per condition, median of {read['frames']} frames",
    )  # fmt: skip
    nominal = read["nominal"]
    table.add_row("nominal", f"{nominal['ms']:.1f}", f"{nominal['cpu_ms']:.1f}", "", "")
    for name, t in read["conditions"].items():
        table.add_row(
            name, f"{t['ms']:.1f}", f"{t['cpu_ms']:.1f}", f"{t['extra_ms']:+.1f}",
            f"{t['extra_cpu_ms']:+.1f}",
        )  # fmt: skip
    console.print(table)


def config_sections() -> dict[str, object]:
    from robot_io.devices import backend_config

    return {
        "robot.sim": backend_config("robot", "sim"),
        "robot.ur": backend_config("robot", "ur"),
        "camera.sim": backend_config("camera", "sim"),
        "camera.realsense": backend_config("camera", "realsense"),
        "camera.openni2": backend_config("camera", "openni2"),
    }
