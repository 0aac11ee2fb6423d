"""The ChArUco board every calibration uses, its board.json, and a printable page.

Board frame (OpenCV's): origin at the outer corner of the first square (top left of the
printed page), x along the squares_x direction, y along squares_y (down the page), z into
the board, away from a camera that sees its printed face. Units m.

    spec = BoardSpec(squares_x=9, squares_y=6, square_m=0.028, marker_m=0.021)
    spec.save("board.json"); page = print_page(spec); page.save("board.pdf", resolution=dpi)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.errors import CalibrationError
from calibration.files import read_json, write_json

SCHEMA = "robolabel.board/1"
MM = 1000.0
PAGES_MM = {"a4": (297.0, 210.0), "letter": (279.4, 215.9), "a3": (420.0, 297.0)}  # landscape

# Dictionaries a printed board is likely to use (tried when a board file does not match).
COMMON_DICTIONARIES = (
    "DICT_4X4_50", "DICT_4X4_100", "DICT_4X4_250", "DICT_4X4_1000",
    "DICT_5X5_50", "DICT_5X5_100", "DICT_5X5_250", "DICT_5X5_1000",
    "DICT_6X6_50", "DICT_6X6_100", "DICT_6X6_250", "DICT_6X6_1000",
    "DICT_7X7_50", "DICT_7X7_100", "DICT_7X7_250", "DICT_7X7_1000",
    "DICT_ARUCO_ORIGINAL",
)  # fmt: skip


def dictionary_size(name: str) -> int:
    """Markers in a predefined ArUco dictionary, e.g. DICT_4X4_50 -> 50."""
    code = getattr(cv2.aruco, name, None)
    if not name.startswith("DICT_") or not isinstance(code, int):
        raise CalibrationError(
            f"unknown ArUco dictionary {name!r}; expected a cv2.aruco name such as "
            f"{', '.join(COMMON_DICTIONARIES[:6])}"
        )
    return int(cv2.aruco.getPredefinedDictionary(code).bytesList.shape[0])


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board as printed: squares per side, square and marker edge in meters (as
    measured on the print), ArUco dictionary name, and OpenCV's legacy pattern flag
    (boards from OpenCV < 4.6 or calib.io with an even squares_y need legacy=True)."""

    squares_x: int = 9
    squares_y: int = 6
    square_m: float = 0.028
    marker_m: float = 0.021
    dictionary: str = "DICT_4X4_50"
    legacy: bool = False

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise CalibrationError(
                f"expected at least 3 x 3 squares, got {self.squares_x} x {self.squares_y}"
            )
        if not 0 < self.marker_m < self.square_m:
            raise CalibrationError(
                f"expected 0 < marker size < square size, got marker {self.marker_m * MM:.2f} mm, "
                f"square {self.square_m * MM:.2f} mm"
            )
        if self.square_m > 0.5:
            raise CalibrationError(
                f"expected square size in meters (< 0.5), got {self.square_m}; sizes in "
                "board.json are meters"
            )
        needed = self.squares_x * self.squares_y // 2
        have = dictionary_size(self.dictionary)
        if needed > have:
            raise CalibrationError(
                f"a {self.squares_x} x {self.squares_y} board needs {needed} markers, "
                f"{self.dictionary} has {have}; choose a larger dictionary (e.g. DICT_4X4_100)"
            )

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) of the squares area in meters."""
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @property
    def corner_count(self) -> int:
        """Inner chessboard corners (the points calibration uses)."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, d
        )
        board.setLegacyPattern(bool(self.legacy))
        return board

    def corners_board(self) -> np.ndarray:
        """(N, 3) inner corners in the board frame (m), index = ChArUco corner id."""
        return np.asarray(self.cv_board().getChessboardCorners(), np.float64).reshape(-1, 3)

    def image(self, px_per_square: int, margin_px: int = 0) -> np.ndarray:
        """(H, W) uint8 picture of the board, exactly px_per_square pixels per square."""
        w = self.squares_x * px_per_square + 2 * margin_px
        h = self.squares_y * px_per_square + 2 * margin_px
        return self.cv_board().generateImage((w, h), marginSize=margin_px, borderBits=1)

    def with_measured_square(self, square_m: float) -> BoardSpec:
        """The same board with the square size measured on the print (marker scaled alike)."""
        return dataclasses.replace(
            self, square_m=square_m, marker_m=self.marker_m * square_m / self.square_m
        )

    def to_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMA, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "board") -> BoardSpec:
        fields = {f.name: f for f in dataclasses.fields(cls)}
        missing = [k for k in fields if k not in d]
        if missing:
            raise CalibrationError(f"{source}: board is missing {', '.join(missing)}")
        try:
            return cls(
                int(d["squares_x"]),
                int(d["squares_y"]),
                float(d["square_m"]),
                float(d["marker_m"]),
                str(d["dictionary"]),
                bool(d["legacy"]),
            )
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"{source}: board values must be numbers ({e})") from None
        except CalibrationError as e:
            raise CalibrationError(f"{source}: {e}") from None

    def save(self, path: Path) -> None:
        write_json(Path(path), self.to_dict())

    @classmethod
    def load(cls, path: Path) -> BoardSpec:
        return cls.from_dict(read_json(Path(path), SCHEMA, "board file (board.json)"), str(path))

    def describe(self) -> str:
        return (
            f"{self.squares_x} x {self.squares_y} squares of {self.square_m * MM:.2f} mm, "
            f"markers {self.marker_m * MM:.2f} mm, {self.dictionary}"
            + (", legacy pattern" if self.legacy else "")
        )


def print_page(spec: BoardSpec, page: str = "a4", dpi: float = 300.0) -> tuple[Any, float]:
    """A printable page (PIL image, landscape) with the board at true scale, a 50 mm scale
    bar and a caption; returns (image, exact dpi): the dpi is adjusted slightly so that a
    square is a whole number of pixels, so the page prints at exactly spec.square_m."""
    from PIL import Image, ImageDraw, ImageFont

    key = page.lower()
    if key not in PAGES_MM:
        raise CalibrationError(f"unknown page {page!r}; known: {', '.join(PAGES_MM)}")
    page_w, page_h = PAGES_MM[key]
    bw, bh = (v * MM for v in spec.size_m)
    if bw > page_w - 20 or bh > page_h - 40:
        raise CalibrationError(
            f"a {bw:.0f} x {bh:.0f} mm board does not fit a {page} page ({page_w:.0f} x "
            f"{page_h:.0f} mm with margins); use fewer or smaller squares or --page a3"
        )
    px_per_square = max(int(round(spec.square_m * MM / 25.4 * dpi)), 8)
    dpi = px_per_square / (spec.square_m * MM / 25.4)
    px_mm = dpi / 25.4
    W, H = int(round(page_w * px_mm)), int(round(page_h * px_mm))
    board = spec.image(px_per_square)
    canvas = Image.new("L", (W, H), 255)
    x0 = (W - board.shape[1]) // 2
    y0 = int(round(8 * px_mm))
    canvas.paste(Image.fromarray(board), (x0, y0))
    draw = ImageDraw.Draw(canvas)
    y = y0 + board.shape[0] + int(round(5 * px_mm))
    bar = int(round(50 * px_mm))
    draw.rectangle([x0, y, x0 + bar, y + int(round(2 * px_mm))], fill=0)
    lines = [
        f"robolabel ChArUco board: {spec.describe()}",
        "Print at 100 % (no 'fit to page'). The bar is 50 mm. Measure across 5 squares and",
        "divide by 5; if it is not the size above, run: robolabel calibrate board --json "
        "board.json --measured-square-mm SIZE",
    ]
    font = ImageFont.load_default(size=max(int(round(3.0 * px_mm)), 8))
    ty = y + int(round(4 * px_mm))
    for line in lines:
        draw.text((x0, ty), line, fill=0, font=font)
        ty += int(round(4.5 * px_mm))
    return canvas, dpi
