"""Importer of a plain folder of color/depth image pairs, for users with their own rigs.

    SRC/camera.json (or camera.yaml, intrinsics.json, intrinsics.yaml; or camera.txt /
        intrinsics.txt holding just the 3x3 K, the size taken from the images), or any camera file
    given as `camera` (e.g. one written by `robolabel calibrate intrinsics`)
        {"width": 640, "height": 480, "fx": .., "fy": .., "cx": .., "cy": ..}   or "K": 3x3
        "dist": [k1, k2, p1, p2, k3]   optional lens distortion (OpenCV order; default none)
        (also ROS's camera_info YAML or a CameraInfo message, camera_info.yaml, and
        pyrealsense2's intrinsics: ppx, ppy, coeffs)
        "depth_scale": 0.001        meters per unit of the depth PNGs (default 0.001 = mm)
        optional: "model", "serial", "objects": ["name", ...] (placed in the frames),
                  "workcell": {"kind": "shelf_bin" | "tote", "id": .., "size": [w, d, h],
                               "T_world_workcell": 4x4}   (none stored when not given)
    SRC/color/NAME.png + SRC/depth/NAME.png     or   SRC/NAME.color.png + SRC/NAME.depth.png
        (rgb/ for color/ too)
        color: 8-bit RGB(A) PNG, or JPEG (NAME.jpg / NAME.color.jpg, also .jpeg: stored in
        the session as PNG, its compression artefacts and all); depth: 16-bit PNG registered
        to the color camera, 0 = no return
    SRC/poses.json (or .yaml), optional: {"NAME": 4x4 T_world_camera (camera-to-world, m)}
    SRC/background/, optional: the empty workcell from the same viewpoints, same layout,
        paired with the object frames by NAME (its own poses.json, else the frame's pose)

Frames sorted by NAME become views 0, 1, ...; all of them form one object round
`round-000`. Without poses every T_world_camera is the identity and session.json says
"camera_poses": false: the labeler then treats every view on its own (a camera-frame
background model from that view's background frame, the workcell the recess under the
image center within the background's surface) and exports carry no usable object poses.
The first frame's median depth must lie within DEPTH_RANGE_M (`depth_range`): a depth unit
off by a power of ten is refused, naming the file and the scale that fits, before anything
is written.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from datasets.atomic import sha256_file
from datasets.errors import SessionError
from datasets.importers import register_importer, staged_session_folder
from datasets.png import png16_to_depth, read_png
from datasets.session import BACKGROUND, DEFAULT_DEPTH_SCALE, Session, round_pass
from robot_io.errors import RobotIOError
from robot_io.types import WORKCELL_KINDS, Intrinsics, RGBDFrame, WorkcellSpec

CAMERA_FILES = (
    "camera.txt",
    "intrinsics.txt",
    "camera.json",
    "camera.yaml",
    "camera.yml",
    "intrinsics.json",
    "intrinsics.yaml",
    "intrinsics.yml",
    "camera_info.yaml",
    "camera_info.yml",
    "camera_info.json",
)
POSE_FILES = ("poses.json", "poses.yaml", "poses.yml")
# distortion models (ROS's names, pyrealsense2's) whose coefficients are OpenCV's k1 k2 p1 p2 k3
OPENCV_DISTORTION = ("plumb_bob", "rational_polynomial", "brown_conrady")
DEFAULT_IMAGE_DEPTH_SCALE = 0.001
# where the median depth of a view lies for an RGB-D camera looking into a workcell (m): a
# depth unit off by a power of ten puts a tote 0.6 m away at 6 m or 6 cm
DEPTH_RANGE_M = (0.1, 5.0)
# of the scales a power of ten apart that fit the range, the hint names the one that puts
# the median nearest this (m, by ratio): a tote seen from an arm
TYPICAL_DEPTH_M = 0.7


def _load_mapping(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise SessionError(f"{path}: expected a text file, got binary data") from None
    try:
        if path.suffix == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as e:  # json and yaml raise their own types
        raise SessionError(
            f"{path}: not valid {path.suffix[1:].upper()} ({str(e).splitlines()[0]})"
        ) from None
    if not isinstance(data, dict):
        raise SessionError(
            f"{path}: expected a mapping at the top level, got {type(data).__name__}"
        )
    return data


def _first(folder: Path, names: tuple[str, ...]) -> Path | None:
    return next((folder / n for n in names if (folder / n).is_file()), None)


def read_k_text(path: Path, width: int, height: int) -> Intrinsics:
    """Intrinsics from a plain-text 3x3 camera matrix (9 numbers, row-major, as the APC and
    ARC toolboxes write them); the image size comes from the images."""
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (UnicodeDecodeError, ValueError):
        raise SessionError(f"{path}: expected 9 numbers of a 3x3 camera matrix K") from None
    if values.size != 9:
        raise SessionError(
            f"{path}: expected 9 numbers of a 3x3 camera matrix K, got {values.size}"
        )
    K = values.reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
        raise SessionError(
            f"{path}: not a camera matrix (fx, fy > 0, last row 0 0 1): {K.tolist()}"
        )
    return Intrinsics.from_K(K, width, height)


def _as_robolabel_camera(d: dict[str, Any], path: Path) -> dict[str, Any]:
    """The camera file's keys as robolabel's, from the other layouts a rig leaves: ROS's
    camera_info YAML (image_width, image_height, camera_matrix.data, distortion_coefficients
    .data), a CameraInfo message (K or k as 9 numbers, D or d), pyrealsense2's intrinsics
    (ppx, ppy, coeffs with its model)."""
    d = dict(d)
    if "width" not in d and "image_width" in d:
        d["width"], d["height"] = d["image_width"], d.get("image_height")
    for key in ("camera_matrix", "k"):
        if "K" not in d and key in d:
            d["K"] = d[key]["data"] if isinstance(d[key], dict) else d[key]
    if "K" in d and np.size(d["K"]) == 9:
        d["K"] = np.reshape(np.asarray(d["K"], dtype=np.float64), (3, 3)).tolist()
    if "cx" not in d and "ppx" in d:
        d["cx"], d["cy"] = d["ppx"], d.get("ppy")
    key = next((k for k in ("distortion_coefficients", "D", "d", "coeffs") if k in d), None)
    if "dist" not in d and key is not None:
        dist = [float(v) for v in (d[key]["data"] if isinstance(d[key], dict) else d[key])]
        model = str(d.get("distortion_model", d.get("model", "plumb_bob"))).lower()
        if any(dist):
            # OpenCV's k1 k2 p1 p2 k3 (rational_polynomial adds k4 k5 k6: only when 0)
            if model not in OPENCV_DISTORTION or any(dist[5:]):
                raise SessionError(
                    f"{path}: distortion model {model!r} with these coefficients is not "
                    "OpenCV's k1 k2 p1 p2 k3; give 'dist' in that order, or undistort the "
                    "images first"
                )
            d["dist"] = (dist + [0.0] * 5)[:5]
    return d


def read_camera(path: Path) -> tuple[Intrinsics, dict[str, Any]]:
    """Intrinsics and the rest of a camera.json / intrinsics.yaml (or the layouts of
    _as_robolabel_camera)."""
    d = _as_robolabel_camera(_load_mapping(path), path)
    try:
        w, h = int(d["width"]), int(d["height"])
        if "K" in d:
            K = np.asarray(d["K"], dtype=np.float64)
            if K.shape != (3, 3):
                raise SessionError(f"{path}: 'K' must be 3x3, got shape {K.shape}")
            intr = Intrinsics.from_K(K, w, h, d.get("dist"))
        else:
            fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
            intr = Intrinsics.from_K([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], w, h, d.get("dist"))
    except KeyError as e:
        raise SessionError(
            f"{path}: expected width, height and either K or fx, fy, cx, cy; {e.args[0]!r} is missing"
        ) from None
    except (TypeError, ValueError, RobotIOError) as e:
        raise SessionError(f"{path}: intrinsics must be numbers ({e})") from None
    return intr, d


COLOR_SUFFIXES = (".png", ".jpg", ".jpeg")
COLOR_FOLDERS = ("color", "rgb")  # beside depth/: the second as BOP and TUM RGB-D name it


def frame_files(folder: Path) -> dict[str, tuple[Path, Path]]:
    """NAME -> (color path, depth path) of a folder in either layout, the color image a
    PNG or a JPEG. A color image without its depth image keeps the depth path (the read
    reports it missing)."""
    folder = Path(folder)
    pairs: dict[str, tuple[Path, Path]] = {}
    for sub in COLOR_FOLDERS:
        if (folder / sub).is_dir():
            for p in sorted((folder / sub).iterdir()):
                if p.suffix.lower() in COLOR_SUFFIXES:
                    _add(pairs, p.stem, p, folder / "depth" / f"{p.stem}.png")
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() in COLOR_SUFFIXES and p.stem.endswith(".color"):
            name = p.stem[: -len(".color")]
            _add(pairs, name, p, folder / f"{name}.depth.png")
    return pairs


def _add(pairs: dict[str, tuple[Path, Path]], name: str, color: Path, depth: Path) -> None:
    if name in pairs and pairs[name][0] != color:
        raise SessionError(
            f"{color}: frame {name!r} has two color images ({pairs[name][0].name} too)"
        )
    pairs[name] = (color, depth)


def read_color(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a color PNG or JPEG; a SessionError naming an unreadable one."""
    if path.suffix.lower() == ".png":
        return read_png(path, "color")
    import cv2

    try:
        data = np.fromfile(path, np.uint8)
    except FileNotFoundError:
        raise SessionError(f"{path}: file is missing") from None
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if bgr is None:
        raise SessionError(f"{path}: not a readable JPEG (damaged or truncated?)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _poses(
    folder: Path, names: list[str], fallback: dict[str, np.ndarray] | None
) -> dict[str, np.ndarray]:
    path = _first(folder, POSE_FILES)
    if path is None:
        return fallback if fallback is not None else {n: np.eye(4) for n in names}
    data = _load_mapping(path)
    poses = {}
    for n in names:
        if n not in data:
            if fallback is not None:
                poses[n] = fallback[n]
                continue
            raise SessionError(f"{path}: no pose for frame {n!r}")
        T = np.asarray(data[n], dtype=np.float64)
        if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise SessionError(f"{path}: pose of {n!r} must be a 4x4 matrix with last row 0 0 0 1")
        poses[n] = T
    return poses


def _workcell(wc: dict[str, Any], cam_path: Path) -> dict[str, Any]:
    """session.json's workcell: what the camera file says and nothing more. Without a
    T_world_workcell (and size) the session has no workcell pose: the labeler then bounds
    the workcell by the background frames' own surface, never by a default pose."""
    kind = wc.get("kind")
    if kind is not None and kind not in WORKCELL_KINDS:
        raise SessionError(
            f"{cam_path}: workcell kind must be one of {WORKCELL_KINDS}, got {kind!r}"
        )
    out: dict[str, Any] = {"kind": kind, "id": str(wc.get("id", kind or "workcell"))}
    T = wc.get("T_world_workcell")
    if T is not None:
        T = np.asarray(T, np.float64)
        if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise SessionError(f"{cam_path}: workcell T_world_workcell must be a 4x4 pose")
        if "size" not in wc and kind is None:
            raise SessionError(
                f"{cam_path}: a workcell T_world_workcell needs its interior size [w, d, h] "
                "(m) or a kind (shelf_bin, tote)"
            )
        size = wc.get("size", WorkcellSpec.default(kind).size if kind else None)
        out["size"] = [float(v) for v in size]
        out["T_world_workcell"] = T.tolist()
    else:
        out["T_world_workcell"] = None
        if "size" in wc:
            out["size"] = [float(v) for v in wc["size"]]
    return out


# a depth image of another size than its colour image is the depth camera's own view
UNREGISTERED = (
    ": the depth must be registered to the color image, pixel for pixel (pyrealsense2: "
    "rs.align(rs.stream.color); OpenNI2: IMAGE_REGISTRATION_DEPTH_TO_COLOR)"
)


def _read(color: Path, depth: Path, K: Intrinsics, scale: float, pose: np.ndarray) -> RGBDFrame:
    if not depth.is_file():
        raise SessionError(f"{depth}: depth file is missing (its color image {color.name} exists)")
    c = read_color(color)
    units = read_png(depth, "depth")
    for path, img in ((color, c), (depth, units)):
        if img.shape[:2] != (K.height, K.width):
            raise SessionError(
                f"{path}: expected {K.width}x{K.height} as in the camera file, got "
                f"{img.shape[1]}x{img.shape[0]}"
                + (UNREGISTERED if path == depth and c.shape[:2] == (K.height, K.width) else "")
            )
    return RGBDFrame(color=c, depth=png16_to_depth(units, scale), intrinsics=K, T_world_camera=pose)


def check_depth_unit(depth: Path, scale: float, depth_range: tuple[float, float]) -> None:
    """Refuse a depth PNG whose median depth at `scale` meters per unit lies outside
    depth_range (m), naming the file and the power of ten of the scale that would put it
    inside (a wrong unit labels nothing, with reasons that do not say why)."""
    units = read_png(depth, "depth")
    valid = units[units > 0]
    if valid.size == 0:
        return
    z = float(np.median(valid)) * scale
    lo, hi = depth_range
    if lo <= z <= hi:
        return
    fits = [scale * 10.0**k for k in range(-3, 4) if lo <= z * 10.0**k <= hi]
    hint = ""
    if fits:
        best = min(fits, key=lambda x: abs(np.log(z * x / scale / TYPICAL_DEPTH_M)))
        hint = f" --depth-scale {best:g} puts it at {z * best / scale:.2f} m;"
    raise SessionError(
        f"{depth}: median depth {z:.3g} m at {scale:g} m per unit, outside {lo:g}-{hi:g} m "
        f"where a camera looking into a workcell sees it: is the depth unit right?{hint} "
        "--depth-range MIN MAX accepts another range"
    )


def import_images(
    src: Path,
    out: Path,
    background: Path | None = None,
    objects: list[str] | None = None,
    camera: Path | None = None,
    depth_scale: float | None = None,
    depth_range: tuple[float, float] = DEPTH_RANGE_M,
) -> Path:
    """Import a folder of color/depth image pairs as the session `out`; return `out`.
    camera: the camera file to use instead of the one in SRC (a camera.json/yaml, or a
    plain-text 3x3 K, `.txt`); depth_scale: meters per unit of the depth PNGs (instead of
    the camera file's, default 0.001); depth_range: (m) where the first frame's median
    depth must lie (check_depth_unit), nothing written otherwise."""
    src, out = Path(src), Path(out)
    cam_path = Path(camera) if camera is not None else _first(src, CAMERA_FILES)
    if cam_path is None:
        raise SessionError(
            f"{src}: expected one of {', '.join(CAMERA_FILES)} with the intrinsics, or --camera FILE"
        )
    if not cam_path.is_file():
        raise SessionError(f"{cam_path}: camera file not found")
    pairs = frame_files(src)
    if not pairs:
        raise SessionError(
            f"{src}: expected color/NAME.png + depth/NAME.png or NAME.color.png + NAME.depth.png"
            " (rgb/ for color/; the color image may be a .jpg)"
        )
    if cam_path.suffix == ".txt":
        first = read_color(pairs[sorted(pairs)[0]][0])
        K, cam = read_k_text(cam_path, first.shape[1], first.shape[0]), {}
    else:
        K, cam = read_camera(cam_path)
    scale = float(
        depth_scale
        if depth_scale is not None
        else cam.get("depth_scale", DEFAULT_IMAGE_DEPTH_SCALE)
    )
    if not scale > 0:
        raise SessionError(f"{cam_path}: depth_scale must be > 0 meters per unit, got {scale}")
    names = sorted(pairs)
    if pairs[names[0]][1].is_file():  # (a missing one is named when the frames are read)
        check_depth_unit(pairs[names[0]][1], scale, depth_range)
    poses = _poses(src, names, None)
    bg_dir = (
        Path(background)
        if background is not None
        else (src / BACKGROUND if (src / BACKGROUND).is_dir() else None)
    )
    bg_pairs: dict[str, tuple[Path, Path]] = {}
    if bg_dir is not None:
        bg_pairs = frame_files(bg_dir)
        missing = [n for n in names if n not in bg_pairs]
        if missing:
            raise SessionError(
                f"{bg_dir}: expected a background image for every frame, missing {', '.join(missing[:5])}"
            )
        bg_poses = _poses(bg_dir, names, poses)
    objects = list(objects if objects is not None else cam.get("objects", []))
    workcell = _workcell(cam.get("workcell", {}), cam_path)
    meta = {
        "workcell": workcell,
        "camera": {
            "model": str(cam.get("model", "")),
            "serial": str(cam.get("serial", "")),
            "width": K.width,
            "height": K.height,
            "K": K.K.tolist(),
            "dist": list(K.dist),
            "depth_scale": DEFAULT_DEPTH_SCALE,
        },
        "T_tool_camera": np.eye(4).tolist(),
        "grid": {
            "name": "images",
            "viewpoints": [
                {"id": i, "T_world_camera": poses[n].tolist()} for i, n in enumerate(names)
            ],
        },
        "objects": objects,
        "camera_poses": _first(src, POSE_FILES) is not None,
        "simulated": False,
        "source": {
            "format": "images",
            "path": str(src.resolve()),
            "frames": {str(i): n for i, n in enumerate(names)},
            "poses_known": _first(src, POSE_FILES) is not None,
            "workcell_pose_known": workcell["T_world_workcell"] is not None,
            "depth_scale": scale,
            "camera_file": str(cam_path.resolve()),
            "camera_file_sha256": sha256_file(cam_path),
        },
    }
    with staged_session_folder(out) as tmp:
        session = Session.create(tmp, meta)
        if bg_dir is not None:
            for view, n in enumerate(names):
                session.write_capture(
                    BACKGROUND, view, _read(*bg_pairs[n], K, scale, bg_poses[n]), None
                )
        pass_name = round_pass(0)
        session.write_round(pass_name, [{"name": o} for o in objects], note=f"imported from {src}")
        for view, n in enumerate(names):
            session.write_capture(pass_name, view, _read(*pairs[n], K, scale, poses[n]), None)
    return out


@register_importer("images")
class ImagesImporter:
    description = (
        "folder of color (PNG or JPEG) / depth PNG pairs + camera.json|yaml (+ poses, background/)"
    )

    def detect(self, src: Path) -> bool:
        src = Path(src)
        return src.is_dir() and _first(src, CAMERA_FILES) is not None

    def run(self, src: Path, out: Path, **options: Any) -> Path:
        return import_images(src, out, **options)
