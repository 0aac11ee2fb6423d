"""Find a ChArUco board in images: corners (CharucoDetector.detectBoard), the board's pose
(board.matchImagePoints + solvePnP), and, when a board is not found, why.

    det = detect_board(image, spec, name="station-03")
    if det.usable: T_camera_board, rms = board_pose(det, spec, intrinsics)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.board import COMMON_DICTIONARIES, BoardSpec
from calibration.errors import CalibrationError
from robot_io.poses import make_pose
from robot_io.types import Intrinsics

MIN_CORNERS = 6  # fewer ChArUco corners than this do not constrain a pose or a calibration


@dataclass
class Detection:
    """The board corners found in one image.

    name: where the image came from; ids: (N,) ChArUco corner ids; corners: (N, 2) float64
    pixel positions; markers: ArUco markers found; size: (width, height) of the image.
    """

    name: str
    ids: np.ndarray
    corners: np.ndarray
    markers: int
    size: tuple[int, int]
    why: str = ""  # why the detection is not usable ("" when it is)
    extra: dict = field(default_factory=dict)

    @property
    def usable(self) -> bool:
        return not self.why

    def object_points(self, spec: BoardSpec) -> np.ndarray:
        """(N, 3) float32 board-frame corners matching `corners`."""
        obj, _ = spec.cv_board().matchImagePoints(
            self.corners.reshape(-1, 1, 2).astype(np.float32), self.ids.reshape(-1, 1)
        )
        return np.asarray(obj, np.float32).reshape(-1, 3)


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def detect_board(image: np.ndarray, spec: BoardSpec, name: str = "image") -> Detection:
    """ChArUco corners of `spec` in an (H, W, 3) RGB or (H, W) gray uint8 image."""
    gray = _gray(image)
    size = (gray.shape[1], gray.shape[0])
    board = spec.cv_board()
    corners, ids, _, marker_ids = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    markers = 0 if marker_ids is None else len(marker_ids)
    if ids is None or len(ids) == 0:
        why = "no board markers found" if markers == 0 else (
            f"{markers} markers but no ChArUco corners (legacy pattern or board size differs)"
        )  # fmt: skip
        return Detection(name, np.zeros(0, int), np.zeros((0, 2)), markers, size, why)
    ids = np.asarray(ids, int).ravel()
    corners = np.asarray(corners, np.float64).reshape(-1, 2)
    why = ""
    if len(ids) < MIN_CORNERS:
        why = f"only {len(ids)} corners (need {MIN_CORNERS})"
    elif board.checkCharucoCornersCollinear(ids.reshape(-1, 1)):
        why = f"the {len(ids)} corners found lie on one line"
    return Detection(name, ids, corners, markers, size, why)


def board_pose(det: Detection, spec: BoardSpec, K: Intrinsics) -> tuple[np.ndarray, float]:
    """(4, 4) T_camera_board of a usable detection (solvePnP, then Levenberg-Marquardt
    refinement) and the RMS reprojection error in pixels."""
    if not det.usable:
        raise CalibrationError(f"{det.name}: no board pose: {det.why}")
    obj = det.object_points(spec).astype(np.float64)
    img = det.corners.reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K.K, K.D, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise CalibrationError(f"{det.name}: solvePnP found no board pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K.K, K.D, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K.K, K.D)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - det.corners) ** 2, axis=1))))
    T = make_pose(cv2.Rodrigues(rvec)[0], tvec.ravel())
    if T[2, 3] <= 0:
        raise CalibrationError(f"{det.name}: board pose behind the camera (z = {T[2, 3]:.3f} m)")
    return T, rms


def diagnose(images: Sequence[np.ndarray], spec: BoardSpec) -> str:
    """Why `spec` finds no board in any of `images`: the dictionary or legacy flag that does,
    or '' when nothing recognisable is there."""
    for image in images[:3]:
        gray = _gray(image)
        flipped = BoardSpec(
            spec.squares_x, spec.squares_y, spec.square_m, spec.marker_m, spec.dictionary,
            not spec.legacy,
        )  # fmt: skip
        if detect_board(gray, flipped).usable:
            return (
                f'the images show this board with legacy={flipped.legacy}; set "legacy": '
                f"{str(flipped.legacy).lower()} in the board file"
            )
        found = []
        for name in COMMON_DICTIONARIES:
            if name == spec.dictionary:
                continue
            d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
            _, ids, _ = cv2.aruco.ArucoDetector(d).detectMarkers(gray)
            if ids is not None and len(ids) >= 4:
                found.append((len(ids), name))
        if found:
            n, name = max(found)
            return (
                f"the images show {n} markers of {name}, the board file says {spec.dictionary}; "
                "use the board file the board was printed from"
            )
    return ""
