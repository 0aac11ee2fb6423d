"""Importer of the MIT-Princeton APC 2016 scene format.

A scene folder holds

    cam.info.txt               header (environment, bin id, object list), the color and depth
                               intrinsics, the depth-to-color extrinsic, the bin-to-world
                               transform and one camera-to-world pose per frame (row-major)
    frame-NNNNNN.color.png     640x480 8-bit RGB
    frame-NNNNNN.depth.png     16-bit, registered to the color camera, circularly shifted
                               right by 3 bits, in 0.1 mm: d = ((raw << 13) | (raw >> 3)) & 0xFFFF
    segm/, masks/, HHA/ ...    derived data of the original system (not imported)

It becomes a session whose workcell is the bin (kind shelf_bin or tote, id "bin_B" or
"tote", T_world_workcell = the bin-to-world transform, so the workcell frame is the APC bin
frame of the pre-scanned bin models, not robolabel's floor-center frame; no size: the
labeler takes the interior from the bin model or from the background pass),
one viewpoint per frame (view i = frame i), and one object round `round-000` holding every
frame with the scene's object list. APC scenes come without arm poses: captures have
T_world_tool = None and the session's T_tool_camera is the identity.

Training-data layout: a scene folder of one placed object comes with the empty-bin frames of
the same viewpoints. They are looked for in `SCENE/empty/`, `SCENE/background/`, or a sibling
folder `SCENE-empty` / `SCENE_empty` (or given explicitly with `background=`), are paired by
frame number (and, when that folder has its own cam.info.txt, checked to be the same
viewpoints), and are written as the session's background pass. Without them the session has
no background pair (multi-object scenes such as the sample scene-0000).

A folder of scene folders (`scene-*` with a cam.info.txt each) imports as a folder of
sessions, one per scene, named like the scene.
"""

from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from datasets.errors import SessionError
from datasets.importers import register_importer, staged_session_folder
from datasets.png import read_png
from datasets.session import BACKGROUND, DEFAULT_DEPTH_SCALE, Session, round_pass
from robot_io.poses import rotation_angle, translation_distance
from robot_io.types import Intrinsics, RGBDFrame, WorkcellSpec

CAM_INFO = "cam.info.txt"
APC_DEPTH_SCALE = 0.0001  # meters per unit of the decoded APC depth (0.1 mm)
BACKGROUND_DIRS = ("empty", "background")
BACKGROUND_SIBLING_SUFFIXES = ("-empty", "_empty")
SAME_VIEW_M = 0.02  # background and object frames of one view: camera origins within 2 cm
SAME_VIEW_RAD = np.deg2rad(2.0)  # and orientations within 2 degrees
_FRAME_RE = re.compile(r"frame-(\d{6})\.color\.png$")


@dataclass
class CamInfo:
    """The contents of one cam.info.txt. Poses are (4, 4) float64, intrinsics (3, 3)."""

    environment: str  # "shelf" or "tote"
    bin_id: str | None  # "A".."L" for a shelf bin, None for the tote
    objects: list[str]
    K_color: np.ndarray
    K_depth: np.ndarray | None
    T_color_depth: np.ndarray | None  # depth camera -> color camera
    T_world_bin: np.ndarray
    T_world_camera: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> pose

    @property
    def workcell_kind(self) -> str:
        return "tote" if self.environment == "tote" or not self.bin_id else "shelf_bin"

    @property
    def workcell_id(self) -> str:
        return "tote" if self.workcell_kind == "tote" else f"bin_{self.bin_id}"


def decode_apc_depth(raw: np.ndarray) -> np.ndarray:
    """(H, W) uint16 APC depth PNG values -> (H, W) float32 meters (0 = no return).

    The PNG stores the 0.1 mm value circularly shifted right by 3 bits; undo it with
    d = ((raw << 13) | (raw >> 3)) & 0xFFFF, meters = d / 10000.
    """
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise SessionError(f"expected a (H, W) uint16 APC depth image, got {raw.dtype} {raw.shape}")
    r = raw.astype(np.uint32)
    units = ((r << 13) | (r >> 3)) & 0xFFFF
    return (units.astype(np.float32) * np.float32(APC_DEPTH_SCALE)).astype(np.float32)


def encode_apc_depth(depth_m: np.ndarray) -> np.ndarray:
    """Inverse of decode_apc_depth: (H, W) float meters -> uint16 APC PNG values."""
    units = np.clip(np.round(np.asarray(depth_m, np.float64) / APC_DEPTH_SCALE), 0, 65535)
    u = units.astype(np.uint32)
    return (((u >> 13) | (u << 3)) & 0xFFFF).astype(np.uint16)


def parse_cam_info(source: Path | str | IO[str], name: str | None = None) -> CamInfo:
    """Parse a cam.info.txt given as a path, or as a text stream (then `name` names it in
    errors)."""
    if isinstance(source, str | Path):
        path = Path(source)
        name = name or str(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise SessionError(f"{path}: file is missing (an APC scene needs {CAM_INFO})") from None
        except UnicodeDecodeError:
            raise SessionError(f"{path}: expected a text file, got binary data") from None
    else:
        text = source.read()
        name = name or getattr(source, "name", "<stream>")
    header: dict[str, str] = {}
    blocks: list[tuple[str, int, list[list[float]]]] = []  # (title, line number, rows)
    for number, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            body = s.lstrip("#").strip()
            key, sep, value = body.partition(":")
            if sep and key.strip() in ("Environment", "Bin ID", "Objects"):
                header[key.strip()] = value.strip()
            else:
                blocks.append((body, number, []))
            continue
        if not blocks:
            raise SessionError(f"{name} line {number}: numbers before any '# ...' section title")
        try:
            blocks[-1][2].append([float(v) for v in s.split()])
        except ValueError:
            raise SessionError(f"{name} line {number}: expected numbers, got {s[:60]!r}") from None

    def matrix(title: str, line: int, rows: list[list[float]], n: int) -> np.ndarray:
        m = np.array(rows, dtype=np.float64) if rows and len({len(r) for r in rows}) == 1 else None
        if m is None or m.shape != (n, n):
            shape = "ragged rows" if m is None else f"{m.shape[0]}x{m.shape[1]}"
            raise SessionError(
                f"{name} line {line}: {title!r}: expected a {n}x{n} matrix, got {shape}"
            )
        if n == 4 and not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
            raise SessionError(f"{name} line {line}: {title!r}: last row is not 0 0 0 1")
        return m

    found: dict[str, np.ndarray] = {}
    poses: dict[int, np.ndarray] = {}
    for title, line, rows in blocks:
        low = title.lower()
        if low.startswith("color camera intrinsic"):
            found["K_color"] = matrix(title, line, rows, 3)
        elif low.startswith("depth camera intrinsic"):
            found["K_depth"] = matrix(title, line, rows, 3)
        elif low.startswith("depth-to-color"):
            found["T_color_depth"] = matrix(title, line, rows, 4)
        elif low.startswith("bin-to-world"):
            found["T_world_bin"] = matrix(title, line, rows, 4)
        elif low.startswith("camera-to-world"):
            m = re.search(r"frame-(\d+)", title)
            if not m:
                raise SessionError(f"{name} line {line}: camera pose without a frame-NNNNNN name")
            poses[int(m.group(1))] = matrix(title, line, rows, 4)
    try:
        objects = json.loads(header.get("Objects", "[]"))
    except json.JSONDecodeError:
        raise SessionError(
            f"{name}: '# Objects:' must be a JSON list of names, got {header['Objects'][:60]!r}"
        ) from None
    if not isinstance(objects, list) or not all(isinstance(o, str) for o in objects):
        raise SessionError(f"{name}: '# Objects:' must be a JSON list of names, got {objects!r}")
    for key, what in (
        ("K_color", "Color camera intrinsic matrix"),
        ("T_world_bin", "Bin-to-world transformation matrix"),
    ):
        if key not in found:
            raise SessionError(f"{name}: expected a '# {what}' section, found none")
    environment = header.get("Environment", "shelf").strip().lower()
    bin_id = header.get("Bin ID", "").strip() or None
    if environment == "tote" or (bin_id and bin_id.upper() in ("N/A", "NA", "NONE", "TOTE")):
        bin_id = None
    return CamInfo(
        environment=environment,
        bin_id=bin_id,
        objects=objects,
        K_color=found["K_color"],
        K_depth=found.get("K_depth"),
        T_color_depth=found.get("T_color_depth"),
        T_world_bin=found["T_world_bin"],
        T_world_camera=poses,
    )


def parse_cam_info_text(text: str, name: str = "<text>") -> CamInfo:
    return parse_cam_info(io.StringIO(text), name)


def scene_frames(scene: Path) -> list[int]:
    """Frame numbers of the frame-NNNNNN.color.png files in a scene folder, sorted."""
    return sorted(int(m.group(1)) for p in Path(scene).iterdir() if (m := _FRAME_RE.match(p.name)))


def read_apc_frame(scene: Path, frame: int, K: Intrinsics, pose: np.ndarray) -> RGBDFrame:
    """Decode frame-NNNNNN.{color,depth}.png of a scene into an RGBDFrame (depth in meters)."""
    scene = Path(scene)
    color_path = scene / f"frame-{frame:06d}.color.png"
    depth_path = scene / f"frame-{frame:06d}.depth.png"
    if not depth_path.is_file():
        raise SessionError(f"{depth_path}: depth file is missing (its color frame exists)")
    color = read_png(color_path, "color")
    depth = decode_apc_depth(read_png(depth_path, "depth"))
    for path, img in ((color_path, color), (depth_path, depth)):
        if img.shape[:2] != (K.height, K.width):
            raise SessionError(
                f"{path}: expected {K.width}x{K.height} like frame-{scene_frames(scene)[0]:06d}, "
                f"got {img.shape[1]}x{img.shape[0]}"
            )
    return RGBDFrame(
        color=color,
        depth=depth,
        intrinsics=K,
        T_world_camera=pose,
        timestamp=0.0,
        device={"model": "Intel RealSense F200", "serial": ""},
    )


def is_scene(path: Path) -> bool:
    path = Path(path)
    return path.is_dir() and (path / CAM_INFO).is_file()


def find_background(scene: Path) -> Path | None:
    """The empty-bin frames that come with a training-data scene, or None."""
    scene = Path(scene)
    candidates = [scene / d for d in BACKGROUND_DIRS]
    candidates += [scene.with_name(scene.name + s) for s in BACKGROUND_SIBLING_SUFFIXES]
    for c in candidates:
        if c.is_dir() and any(_FRAME_RE.match(p.name) for p in c.iterdir()):
            return c
    return None


def _check_background(
    scene: Path, bg: Path, info: CamInfo, frames: list[int]
) -> dict[int, np.ndarray]:
    """Background pose per frame; checks the empty-bin frames are the same viewpoints."""
    bg_frames = set(scene_frames(bg))
    missing = [f for f in frames if f not in bg_frames]
    if missing:
        raise SessionError(
            f"{bg}: expected an empty-bin frame for every frame of {scene.name}, missing "
            + ", ".join(f"frame-{f:06d}" for f in missing[:5])
            + (" ..." if len(missing) > 5 else "")
        )
    if not (bg / CAM_INFO).is_file():
        return {f: info.T_world_camera[f] for f in frames}
    bg_info = parse_cam_info(bg / CAM_INFO)
    if not np.allclose(bg_info.K_color, info.K_color, rtol=1e-4, atol=1e-3):
        raise SessionError(f"{bg / CAM_INFO}: color intrinsics differ from {scene / CAM_INFO}")
    poses = {}
    for f in frames:
        if f not in bg_info.T_world_camera:
            raise SessionError(f"{bg / CAM_INFO}: no camera pose for frame-{f:06d}")
        a, b = info.T_world_camera[f], bg_info.T_world_camera[f]
        dt, dr = translation_distance(a, b), rotation_angle(a, b)
        if dt > SAME_VIEW_M or dr > SAME_VIEW_RAD:
            raise SessionError(
                f"{bg}: frame-{f:06d} is not the viewpoint of {scene.name}'s frame-{f:06d} "
                f"(camera {dt * 1000:.0f} mm, {np.rad2deg(dr):.1f} deg apart; expected within "
                f"{SAME_VIEW_M * 1000:.0f} mm, {np.rad2deg(SAME_VIEW_RAD):.0f} deg)"
            )
        poses[f] = b
    return poses


def _session_meta(
    scene: Path, info: CamInfo, K: Intrinsics, frames: list[int], bg: Path | None
) -> dict[str, Any]:
    spec = WorkcellSpec.default(info.workcell_kind)
    camera: dict[str, Any] = {
        "model": "Intel RealSense F200",
        "serial": "",
        "width": K.width,
        "height": K.height,
        "K": info.K_color.tolist(),
        "depth_scale": DEFAULT_DEPTH_SCALE,
    }
    if info.K_depth is not None:
        camera["depth_sensor_K"] = info.K_depth.tolist()
    if info.T_color_depth is not None:
        camera["T_color_depth"] = info.T_color_depth.tolist()
    return {
        "workcell": {
            "kind": spec.kind,
            "id": info.workcell_id,
            "T_world_workcell": info.T_world_bin.tolist(),
            "frame": "apc2016 bin coordinates (the frame of models/bins/*.ply)",
        },
        "camera": camera,
        "T_tool_camera": np.eye(4).tolist(),
        "grid": {
            "name": f"apc2016-{info.workcell_kind}",
            "viewpoints": [
                {"id": i, "T_world_camera": info.T_world_camera[f].tolist()}
                for i, f in enumerate(frames)
            ],
        },
        "objects": list(info.objects),
        "simulated": False,
        "source": {
            "format": "apc2016",
            "path": str(scene.resolve()),
            "background_path": None if bg is None else str(bg.resolve()),
            "frames": {str(i): f"frame-{f:06d}" for i, f in enumerate(frames)},
            "note": "no arm poses in APC data: T_world_tool is null and T_tool_camera the identity",
        },
    }


def import_scene(
    scene: Path, out: Path, background: Path | None = None, find_empty: bool = True
) -> Path:
    """Import one APC 2016 scene folder as a session at `out` (written under a temporary
    name and renamed, so a failed import leaves nothing). Returns `out`."""
    scene, out = Path(scene), Path(out)
    info = parse_cam_info(scene / CAM_INFO)
    frames = scene_frames(scene)
    if not frames:
        raise SessionError(f"{scene}: expected frame-NNNNNN.color.png files, found none")
    no_pose = [f for f in frames if f not in info.T_world_camera]
    if no_pose:
        raise SessionError(f"{scene / CAM_INFO}: no camera pose for frame-{no_pose[0]:06d}")
    bg = (
        Path(background)
        if background is not None
        else (find_background(scene) if find_empty else None)
    )
    if bg is not None and not bg.is_dir():
        raise SessionError(f"{bg}: background folder does not exist")
    bg_poses = _check_background(scene, bg, info, frames) if bg is not None else {}
    first = read_png(scene / f"frame-{frames[0]:06d}.color.png", "color")
    K = Intrinsics.from_K(info.K_color, first.shape[1], first.shape[0])
    with staged_session_folder(out) as tmp:
        session = Session.create(tmp, _session_meta(scene, info, K, frames, bg))
        if bg is not None:
            for view, f in enumerate(frames):
                session.write_capture(BACKGROUND, view, read_apc_frame(bg, f, K, bg_poses[f]), None)
        pass_name = round_pass(0)
        session.write_round(
            pass_name, [{"name": n} for n in info.objects], note=f"imported from {scene.name}"
        )
        for view, f in enumerate(frames):
            session.write_capture(
                pass_name, view, read_apc_frame(scene, f, K, info.T_world_camera[f]), None
            )
    return out


def import_apc2016(
    src: Path, out: Path, background: Path | None = None, find_empty: bool = True
) -> Path:
    """Import an APC 2016 scene folder as the session `out`, or a folder of scene folders as
    a folder `out` of sessions (one per scene, same names). Returns `out`."""
    src, out = Path(src), Path(out)
    if is_scene(src):
        return import_scene(src, out, background=background, find_empty=find_empty)
    scenes = sorted(p for p in src.iterdir() if is_scene(p)) if src.is_dir() else []
    names = {p.name for p in scenes}
    scenes = [  # SCENE-empty next to SCENE is SCENE's background pass, not a scene
        p
        for p in scenes
        if not any(
            p.name.endswith(s) and p.name[: -len(s)] in names for s in BACKGROUND_SIBLING_SUFFIXES
        )
    ]
    if not scenes:
        raise SessionError(
            f"{src}: expected an APC scene folder with {CAM_INFO}, or a folder of them"
        )
    if background is not None:
        raise SessionError(
            "background= applies to one scene; give a scene folder, not a folder of scenes"
        )
    if out.exists() and any(out.iterdir()):
        raise SessionError(f"{out} already exists and is not empty; choose a new --out")
    for scene in scenes:
        import_scene(scene, out / scene.name, find_empty=find_empty)
    return out


@register_importer("apc2016")
class APC2016Importer:
    description = (
        "MIT-Princeton APC 2016 scene folder (cam.info.txt + frame-NNNNNN.{color,depth}.png)"
    )

    def detect(self, src: Path) -> bool:
        src = Path(src)
        if is_scene(src):
            return True
        return src.is_dir() and any(is_scene(p) for p in src.iterdir())

    def run(self, src: Path, out: Path, **options: Any) -> Path:
        return import_apc2016(src, out, **options)
