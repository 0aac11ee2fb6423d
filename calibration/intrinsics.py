"""Camera intrinsics from board images (cv2.calibrateCamera), and the camera file.

    result = calibrate_intrinsics([detect_board(img, spec, name) for ...], spec)
    write_camera_file("camera.json", result)          # `collect --intrinsics`, `import images --camera`
    K, record = read_camera_file("camera.json")

The model is OpenCV's pinhole with Brown-Conrady distortion k1 k2 p1 p2 k3 (what
robot_io.types.Intrinsics carries). Coverage is the share of the cells of an 8 x 6 grid
over the image that hold at least one detected corner in some image: distortion is only
measured where corners were seen, so a low coverage is warned about.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.board import BoardSpec
from calibration.detection import Detection
from calibration.errors import CalibrationError
from calibration.files import read_json, write_json
from robot_io.errors import RobotIOError
from robot_io.types import Intrinsics

SCHEMA = "robolabel.camera/1"
MIN_IMAGES = 5
COVERAGE_GRID = (8, 6)
MIN_COVERAGE = 0.6  # warn below this share of the image's grid cells holding corners
MAX_RMS_PX = 1.0  # warn above this RMS reprojection error


@dataclass
class IntrinsicsResult:
    """A calibration: intrinsics (with distortion), RMS and per-image reprojection errors
    (px), coverage (0..1), the standard deviations OpenCV estimates (px), warnings."""

    intrinsics: Intrinsics
    rms_px: float
    per_image: list[dict[str, Any]]
    coverage: float
    std_px: dict[str, float]
    board: BoardSpec
    skipped: list[dict[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        K = self.intrinsics
        return {
            "schema": SCHEMA,
            "width": K.width,
            "height": K.height,
            "fx": K.fx,
            "fy": K.fy,
            "cx": K.cx,
            "cy": K.cy,
            "K": K.K.tolist(),
            "dist": list(K.dist),
            "rms_px": self.rms_px,
            "std_px": self.std_px,
            "coverage": self.coverage,
            "images": len(self.per_image),
            "per_image": self.per_image,
            "skipped": self.skipped,
            "warnings": self.warnings,
            "board": self.board.to_dict(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            **(extra or {}),
        }


def coverage(detections: Sequence[Detection], size: tuple[int, int]) -> float:
    """Share of the COVERAGE_GRID cells over the image holding a corner of some image."""
    gx, gy = COVERAGE_GRID
    hit = np.zeros((gy, gx), bool)
    for d in detections:
        if len(d.corners):
            i = np.clip((d.corners[:, 0] / size[0] * gx).astype(int), 0, gx - 1)
            j = np.clip((d.corners[:, 1] / size[1] * gy).astype(int), 0, gy - 1)
            hit[j, i] = True
    return float(hit.mean())


def check_detections(detections: Sequence[Detection], skip_unusable: bool) -> list[Detection]:
    """The usable detections; raises naming every image without a usable board unless
    `skip_unusable` (then they are dropped)."""
    bad = [d for d in detections if not d.usable]
    if bad and not skip_unusable:
        listed = "; ".join(f"{d.name} ({d.why})" for d in bad[:8])
        more = f" and {len(bad) - 8} more" if len(bad) > 8 else ""
        raise CalibrationError(
            f"board not found in {len(bad)} of {len(detections)} images: {listed}{more}; remove "
            "them or pass --skip-unusable to use the others"
        )
    return [d for d in detections if d.usable]


def calibrate_intrinsics(
    detections: Sequence[Detection], spec: BoardSpec, skip_unusable: bool = False
) -> IntrinsicsResult:
    """Intrinsics of the camera that took the images (all of one size) of `detections`."""
    if not detections:
        raise CalibrationError("no images to calibrate from")
    sizes = {d.size for d in detections}
    if len(sizes) != 1:
        raise CalibrationError(
            f"expected images of one size, got {sorted(sizes)} (e.g. {detections[0].name})"
        )
    size = detections[0].size
    good = check_detections(detections, skip_unusable)
    if len(good) < MIN_IMAGES:
        raise CalibrationError(
            f"expected at least {MIN_IMAGES} images with a usable board, got {len(good)} of "
            f"{len(detections)}; take more images, the board tilted and in different places"
        )
    obj = [d.object_points(spec) for d in good]
    img = [d.corners.reshape(-1, 1, 2).astype(np.float32) for d in good]
    flags = 0
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, D, _, _, std, _, per_view = cv2.calibrateCameraExtended(
        obj, img, size, None, None, flags=flags, criteria=criteria
    )
    D = np.asarray(D, np.float64).ravel()
    try:
        intr = Intrinsics.from_K(K, size[0], size[1], D[:5])
    except RobotIOError as e:
        raise CalibrationError(f"calibrateCamera returned an unusable camera: {e}") from None
    std = np.asarray(std, np.float64).ravel()
    per_image = [
        {"image": d.name, "corners": int(len(d.ids)), "rms_px": float(e)}
        for d, e in zip(good, np.asarray(per_view).ravel(), strict=True)
    ]
    cov = coverage(good, size)
    result = IntrinsicsResult(
        intr,
        float(rms),
        per_image,
        cov,
        {k: float(v) for k, v in zip(("fx", "fy", "cx", "cy"), std[:4], strict=True)},
        spec,
        skipped=[{"image": d.name, "why": d.why} for d in detections if not d.usable],
    )
    if cov < MIN_COVERAGE:
        result.warnings.append(
            f"the corners cover {cov:.0%} of the image (8 x 6 cells); distortion is only "
            f"known where corners were seen: add images with the board near the edges and "
            f"corners (aim for >= {MIN_COVERAGE:.0%})"
        )
    if rms > MAX_RMS_PX:
        worst = max(per_image, key=lambda p: p["rms_px"])
        result.warnings.append(
            f"RMS reprojection error {rms:.2f} px > {MAX_RMS_PX} px (worst {worst['image']} "
            f"{worst['rms_px']:.2f} px): blurred images, a bent board or wrong board sizes"
        )
    return result


def write_camera_file(
    path: Path, result: IntrinsicsResult, extra: dict[str, Any] | None = None
) -> None:
    write_json(Path(path), result.to_dict(extra))


def read_camera_file(path: Path) -> tuple[Intrinsics, dict[str, Any]]:
    """Intrinsics (with distortion) of a camera file, and the whole record."""
    path = Path(path)
    d = read_json(path, SCHEMA, "camera file (robolabel calibrate intrinsics)")
    try:
        K = Intrinsics.from_K(d["K"], int(d["width"]), int(d["height"]), d.get("dist"))
    except KeyError as e:
        raise CalibrationError(f"{path}: camera file is missing {e}") from None
    except (TypeError, ValueError, IndexError, RobotIOError) as e:
        raise CalibrationError(f"{path}: camera file has unusable intrinsics ({e})") from None
    if not (K.fx > 0 and K.fy > 0):
        raise CalibrationError(f"{path}: expected positive focal lengths, got {K.fx}, {K.fy}")
    return K, d
