"""Command line of calibration (the only module of calibration that knows Typer):
`robolabel calibrate board | intrinsics | hand-eye` (and `workcell`, added by datasets/cli.py,
which can read sessions)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

app = typer.Typer()
calibrate = typer.Typer(
    no_args_is_help=True,
    help=(
        "Calibrate a real rig, in this order: print a board, the camera's intrinsics, the "
        "hand-eye (where the camera sits on the flange), then the workcell's pose from a "
        "session's background pass."
    ),
)
app.add_typer(calibrate, name="calibrate")
console = Console()


def _refuse_existing(path: Path, force: bool) -> None:
    from calibration.errors import CalibrationError

    if path.exists() and not force:
        raise CalibrationError(f"{path} already exists; choose another --out or pass --force")


@calibrate.command("board")
def board_cmd(
    out: Annotated[
        Path | None, typer.Option(help="The printable page to write: a .pdf or a .png.")
    ] = None,
    json_path: Annotated[
        Path | None,
        typer.Option("--json", help="The board file (default: --out with the suffix .json)."),
    ] = None,
    squares_x: Annotated[int, typer.Option(help="Squares along the long side.")] = 9,
    squares_y: Annotated[int, typer.Option(help="Squares along the short side.")] = 6,
    square_mm: Annotated[float, typer.Option(help="Square edge in mm.")] = 28.0,
    marker_mm: Annotated[float, typer.Option(help="ArUco marker edge in mm.")] = 21.0,
    dictionary: Annotated[str, typer.Option(help="ArUco dictionary (cv2.aruco name).")] = (
        "DICT_4X4_50"
    ),
    legacy: Annotated[
        bool, typer.Option("--legacy", help="OpenCV's pre-4.6 pattern (older prints, calib.io).")
    ] = False,
    page: Annotated[str, typer.Option(help="Paper: a4, letter or a3 (landscape).")] = "a4",
    dpi: Annotated[
        float, typer.Option(help="Print resolution (adjusted slightly, see below).")
    ] = 300.0,
    measured_square_mm: Annotated[
        float | None,
        typer.Option(
            "--measured-square-mm",
            help="Rewrite the --json board file with the square size measured on the print.",
        ),
    ] = None,
) -> None:
    """Write a printable ChArUco board at true scale and its board.json.

    Print the page at 100 % (no "fit to page") on a flat, stiff backing. Then measure the
    printed squares: measure across 5 squares with calipers or a steel rule and divide by 5.
    If the result differs from --square-mm, record what was printed:
    `robolabel calibrate board --json board.json --measured-square-mm 27.9` (the marker size
    is scaled alike). Every other `calibrate` command takes the board.json."""
    from calibration.board import MM, BoardSpec, print_page
    from calibration.errors import CalibrationError

    if measured_square_mm is not None:
        if json_path is None:
            raise CalibrationError("--measured-square-mm needs --json BOARD_FILE to rewrite")
        spec = BoardSpec.load(json_path).with_measured_square(measured_square_mm / MM)
        spec.save(json_path)
        console.print(f"[green]board file[/] {json_path}: {spec.describe()}")
        return
    if out is None:
        raise typer.BadParameter("give --out board.pdf (or .png)", param_hint="--out")
    if out.suffix.lower() not in (".pdf", ".png"):
        raise CalibrationError(f"expected --out to end in .pdf or .png, got {out.name}")
    spec = BoardSpec(squares_x, squares_y, square_mm / MM, marker_mm / MM, dictionary, legacy)
    image, exact_dpi = print_page(spec, page, dpi)
    json_path = json_path or out.with_suffix(".json")
    if out.suffix.lower() == ".pdf":
        image.save(out, "PDF", resolution=exact_dpi)
    else:
        image.save(out, "PNG", dpi=(exact_dpi, exact_dpi))
    spec.save(json_path)
    console.print(f"[green]board[/] {out} ({page}, {exact_dpi:.2f} dpi) and {json_path}")
    console.print(f"{spec.describe()}; print at 100 %, then measure one square (see --help)")


def _devices(robot: str | None, robot_host: str | None, camera: str, workcell: str,
             board: Path, seed: int, serial: str | None, uri: str | None,
             camera_file: Path | None) -> tuple[Any, Any, dict[str, Any]]:  # fmt: skip
    """(arm or None, camera, a record of both) built from the command's flags; the simulated
    camera lays the board of --board in its workcell."""
    from robot_io.devices import make_arm, make_camera

    cam_opts: dict[str, Any] = {}
    if camera == "sim":
        cam_opts = {"workcell": workcell, "seed": seed, "board": str(board)}
    for key, value in {"serial": serial, "uri": uri, "file": camera_file}.items():
        if value is not None:
            cam_opts[key] = str(value)
    arm_opts: dict[str, Any] = {}
    if robot == "sim":
        arm_opts["seed"] = seed
    if robot_host:
        arm_opts["host"] = robot_host
    arm = make_arm(robot, arm_opts) if robot else None
    cam = make_camera(camera, cam_opts)
    return arm, cam, {"robot": robot, "robot_options": arm_opts, "camera": camera,
                      "camera_options": cam_opts}  # fmt: skip


def _start_pose(value: str | None):
    if value is None:
        return None
    from calibration.errors import CalibrationError
    from robot_io.poses import from_xyz_rotvec

    try:
        v = [float(x) for x in value.split(",")]
    except ValueError:
        v = []
    if len(v) != 6:
        raise CalibrationError(f"expected --start-pose x,y,z,rx,ry,rz (m, rad), got {value!r}")
    return from_xyz_rotvec(v)


def _capture(arm, camera, spec, folder: Path, robot: str, start_pose, record,
             settle_s: float = 0.25) -> Any:  # fmt: skip
    from calibration.hand_eye import default_T_tool_camera
    from calibration.procedures import run_stations
    from calibration.stations import wait_settled

    def on_station(k: int, n: int, s) -> None:
        console.print(f"station {s.id:2d} ({k}/{n})")

    def settle(a):
        return a.tool_pose() if robot == "sim" else wait_settled(a, window_s=settle_s)

    with arm, camera:
        camera.follow(arm, default_T_tool_camera())
        run = run_stations(
            arm, camera, spec, folder, default_T_tool_camera(), camera.intrinsics,
            start_pose=start_pose, settle=settle,
            discard_frames=0 if record["camera"] == "sim" else 2,
            devices=record, on_station=on_station,
        )  # fmt: skip
    console.print(f"[green]{len(run.journaled())} stations[/] in {run.path}")
    return run


def _handheld(camera, frames: int, folder: Path) -> list[tuple[str, Any]]:
    """Frames of a board moved by hand: one per Enter, saved to folder/frame-NN.png."""
    import cv2

    from calibration.errors import CalibrationError
    from calibration.files import atomic_write_bytes

    if folder.exists() and any(folder.iterdir()):
        raise CalibrationError(f"{folder} is not empty; give a new --stations folder")
    images = []
    with camera:
        for i in range(frames):
            typer.prompt(
                f"frame {i + 1}/{frames}: hold the board still somewhere new (tilted, near an "
                "edge or corner of the image), then press Enter",
                default="", show_default=False, prompt_suffix=" ",
            )  # fmt: skip
            frame = camera.read()
            ok, buf = cv2.imencode(".png", cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
            path = folder / f"frame-{i:02d}.png"
            atomic_write_bytes(path, buf.tobytes())
            images.append((str(path), frame.color))
    return images


RobotOpt = Annotated[str | None, typer.Option(help="Arm backend that moves the camera: sim or ur.")]
HostOpt = Annotated[str | None, typer.Option(help="UR controller address (with --robot ur).")]
CameraOpt = Annotated[str | None, typer.Option(help="Camera backend: sim, realsense or openni2.")]
WorkcellOpt = Annotated[str, typer.Option(help="Simulator only: shelf_bin or tote (board inside).")]
StationsOpt = Annotated[
    Path | None, typer.Option(help="Folder for the captures (default: beside --out); resumable.")
]
SettleOpt = Annotated[
    float,
    typer.Option(
        "--settle-s",
        help="Before each capture the reported pose must stay still this long (s); the "
        "simulated arm settles at once.",
    ),
]
StartOpt = Annotated[
    str | None,
    typer.Option(
        help="Tool pose x,y,z,rx,ry,rz (m, rad) to move to first, from where the camera sees "
        "the board (default: where the arm is)."
    ),
]


@calibrate.command("intrinsics")
def intrinsics_cmd(
    board: Annotated[Path, typer.Option(help="The board file (robolabel calibrate board).")],
    out: Annotated[Path, typer.Option(help="The camera file to write (JSON).")],
    images: Annotated[
        Path | None, typer.Option(help="A folder of board images (or a station folder).")
    ] = None,
    camera: CameraOpt = None,
    robot: RobotOpt = None,
    robot_host: HostOpt = None,
    stations: StationsOpt = None,
    frames: Annotated[int, typer.Option(help="Hand-held: frames to take.")] = 15,
    workcell: WorkcellOpt = "tote",
    seed: Annotated[int, typer.Option(help="Simulator seed.")] = 0,
    start_pose: StartOpt = None,
    settle_s: SettleOpt = 0.25,
    serial: Annotated[str | None, typer.Option(help="RealSense serial.")] = None,
    uri: Annotated[str | None, typer.Option(help="OpenNI2 device URI.")] = None,
    camera_file: Annotated[
        Path | None,
        typer.Option(help="Play back a recording (.bag/.db3 for realsense, .oni for openni2)."),
    ] = None,
    skip_unusable: Annotated[
        bool, typer.Option("--skip-unusable", help="Calibrate from the images that show the board.")
    ] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing --out.")] = False,
) -> None:
    """Camera intrinsics (fx fy cx cy, distortion k1 k2 p1 p2 k3) from board images.

    From a folder (--images DIR), or live (--camera): with --robot the arm moves the camera
    through calibration stations around the board (the same stations `calibrate hand-eye
    --from` solves again); without one you hold the board in front of the camera and press
    Enter for each of --frames images. Writes the RMS and per-image reprojection errors and
    warns when the corners cover too little of the image. `collect --intrinsics` and
    `import images --camera` take the file."""
    from calibration.board import BoardSpec
    from calibration.errors import CalibrationError
    from calibration.intrinsics import write_camera_file
    from calibration.procedures import images_of_run, intrinsics_from_images, read_image_folder

    _refuse_existing(out, force)
    spec = BoardSpec.load(board)
    extra: dict[str, Any] = {}
    if images is not None:
        named = read_image_folder(images)
        extra["source"] = str(images)
    elif camera is not None:
        if camera == "sim" and robot is None:
            raise CalibrationError("the simulated camera cannot be moved by hand: add --robot sim")
        folder = stations or out.with_name(out.stem + "-stations")
        arm, cam, record = _devices(robot, robot_host, camera, workcell, board, seed, serial,
                                    uri, camera_file)  # fmt: skip
        if arm is None:
            named = _handheld(cam, frames, folder)
        else:
            run = _capture(arm, cam, spec, folder, robot, _start_pose(start_pose), record, settle_s)
            named = images_of_run(run)
        extra.update(source=str(folder), model=cam.info().get("model", ""),
                     serial=cam.info().get("serial", ""))  # fmt: skip
    else:
        raise typer.BadParameter("give --images DIR or --camera TYPE", param_hint="--images")
    result = intrinsics_from_images(named, spec, skip_unusable)
    write_camera_file(out, result, extra)
    K = result.intrinsics
    console.print(
        f"[green]camera file[/] {out}: fx {K.fx:.2f} fy {K.fy:.2f} cx {K.cx:.2f} cy {K.cy:.2f} "
        f"dist {', '.join(f'{v:.4f}' for v in K.dist)}; RMS {result.rms_px:.3f} px over "
        f"{len(result.per_image)} images, coverage {result.coverage:.0%}"
    )
    for s in result.skipped:
        console.print(f"[yellow]skipped[/] {s['image']}: {s['why']}")
    for w in result.warnings:
        console.print(f"[yellow]warning:[/] {w}")


@calibrate.command("hand-eye")
def hand_eye_cmd(
    out: Annotated[Path, typer.Option(help="The hand-eye file to write (JSON).")],
    board: Annotated[
        Path | None, typer.Option(help="The board file (not needed with --from).")
    ] = None,
    from_dir: Annotated[
        Path | None, typer.Option("--from", help="Solve again from a station folder, no devices.")
    ] = None,
    intrinsics: Annotated[
        Path | None,
        typer.Option(help="Camera file (calibrate intrinsics); default: the camera's own."),
    ] = None,
    robot: RobotOpt = None,
    robot_host: HostOpt = None,
    camera: CameraOpt = None,
    stations: StationsOpt = None,
    workcell: WorkcellOpt = "tote",
    seed: Annotated[int, typer.Option(help="Simulator seed.")] = 0,
    start_pose: StartOpt = None,
    settle_s: SettleOpt = 0.25,
    serial: Annotated[str | None, typer.Option(help="RealSense serial.")] = None,
    uri: Annotated[str | None, typer.Option(help="OpenNI2 device URI.")] = None,
    skip_unusable: Annotated[
        bool, typer.Option("--skip-unusable", help="Solve from the stations that show the board.")
    ] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing --out.")] = False,
) -> None:
    """Eye-in-hand calibration: T_tool_camera from a board fixed in the workcell.

    Jog the arm so the camera sees the whole board (or give --start-pose), then run. The
    command plans at least 12 stations around the board (rotations about three axes, each
    checked reachable and inside the workspace box before anything moves), waits for the
    arm to settle at each, captures, detects the board (detectBoard + solvePnP), solves with
    every cv2.calibrateHandEye method and keeps the one that best predicts held-out
    stations. The stations are journaled: the same command resumes an interrupted run, and
    `--from FOLDER` solves again offline. Writes per-station residuals (mm, deg)."""
    from calibration.board import BoardSpec
    from calibration.errors import CalibrationError
    from calibration.hand_eye_file import write_hand_eye_file
    from calibration.intrinsics import read_camera_file
    from calibration.procedures import hand_eye_from_run
    from calibration.stations import StationRun

    _refuse_existing(out, force)
    if from_dir is not None:
        run = StationRun.open(from_dir)
        if board is not None and BoardSpec.load(board) != run.board:
            raise CalibrationError(
                f"{from_dir} was captured with {run.board.describe()}, --board is "
                f"{BoardSpec.load(board).describe()}"
            )
    else:
        if board is None or robot is None or camera is None:
            raise typer.BadParameter("give --board, --robot and --camera, or --from FOLDER")
        spec = BoardSpec.load(board)
        folder = stations or out.with_name(out.stem + "-stations")
        arm, cam, record = _devices(robot, robot_host, camera, workcell, board, seed, serial,
                                    uri, None)  # fmt: skip
        run = _capture(arm, cam, spec, folder, robot, _start_pose(start_pose), record, settle_s)
    K = read_camera_file(intrinsics)[0] if intrinsics is not None else run.intrinsics
    result = hand_eye_from_run(run, K, skip_unusable)
    write_hand_eye_file(out, result, {
        "board": run.board.to_dict(), "intrinsics": K.to_dict(), "stations_dir": str(run.path),
        "intrinsics_file": str(intrinsics) if intrinsics else None,
    })  # fmt: skip
    import numpy as np
    from rich.table import Table

    table = Table("method", "held-out mm", "t vs chosen mm", title="hand-eye methods")
    X = result.T_tool_camera
    for m, v in result.methods.items():
        d = np.linalg.norm(v["T_tool_camera"][:3, 3] - X[:3, 3]) * 1000
        table.add_row(m + (" (chosen)" if m == result.method else ""), f"{v['held_out_mm']:.3f}",
                      f"{d:.3f}")  # fmt: skip
    console.print(table)
    t_mm, r_deg = result.max_residual
    console.print(
        f"[green]hand-eye file[/] {out}: {result.method}, t = "
        f"{np.round(X[:3, 3] * 1000, 2).tolist()} mm; {len(result.stations)} stations, largest "
        f"residual {t_mm:.2f} mm / {r_deg:.3f} deg"
    )
