"""The board file, the printable page at true scale, and `robolabel calibrate board`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from calibration.board import BoardSpec, print_page
from calibration.errors import CalibrationError
from robolabel import app

runner = CliRunner()


def test_board_file_round_trip(tmp_path):
    spec = BoardSpec(7, 5, 0.035, 0.026, "DICT_5X5_100", legacy=True)
    spec.save(tmp_path / "b.json")
    assert BoardSpec.load(tmp_path / "b.json") == spec
    assert spec.corner_count == 24 and spec.size_m == pytest.approx((0.245, 0.175))
    corners = spec.corners_board()
    assert corners.shape == (24, 3)
    np.testing.assert_allclose(corners[0], [0.035, 0.035, 0.0], atol=1e-7)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"marker_m": 0.03}, "marker size < square size"),
        ({"squares_x": 2}, "at least 3 x 3"),
        ({"dictionary": "DICT_9X9_1"}, "unknown ArUco dictionary"),
        ({"squares_x": 12, "squares_y": 10, "dictionary": "DICT_4X4_50"}, "needs 60 markers"),
        ({"square_m": 28.0, "marker_m": 21.0}, "meters"),
    ],
)
def test_bad_boards_are_refused(kwargs, match):
    with pytest.raises(CalibrationError, match=match):
        BoardSpec(**kwargs)


def test_bad_board_file_names_itself(tmp_path):
    p = tmp_path / "board.json"
    p.write_text(json.dumps({"schema": "robolabel.board/1", "squares_x": 9}))
    with pytest.raises(CalibrationError, match=f"{p}: board is missing squares_y"):
        BoardSpec.load(p)
    p.write_text("{}")
    with pytest.raises(CalibrationError, match="expected a board file"):
        BoardSpec.load(p)


def test_page_prints_squares_at_their_true_size():
    spec = BoardSpec()
    page, dpi = print_page(spec, "a4", 300)
    px_per_mm = dpi / 25.4
    assert page.size == (round(297 * px_per_mm), round(210 * px_per_mm))
    a = np.asarray(page)
    # the first square is black; measure its edge along the top row of squares
    y0 = int(np.argmax(a.min(axis=1) == 0))
    row = a[y0 + 5] < 128
    x0 = int(np.argmax(row))
    x1 = x0 + int(np.argmax(~row[x0:]))
    assert (x1 - x0) / px_per_mm == pytest.approx(spec.square_m * 1000, abs=0.01)
    with pytest.raises(CalibrationError, match="does not fit"):
        print_page(BoardSpec(12, 9, 0.04, 0.03, "DICT_4X4_100"), "a4")


def test_calibrate_board_command(tmp_path):
    out = tmp_path / "board.pdf"
    result = runner.invoke(app, ["calibrate", "board", "--out", str(out), "--square-mm", "30", "--squares-x", "8", "--squares-y", "5",
                                 "--marker-mm", "22"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert out.read_bytes().startswith(b"%PDF")
    spec = BoardSpec.load(tmp_path / "board.json")
    assert spec.square_m == pytest.approx(0.030) and spec.marker_m == pytest.approx(0.022)
    # after printing, the measured square rewrites the board file (markers scaled alike)
    result = runner.invoke(app, ["calibrate", "board", "--json", str(tmp_path / "board.json"),
                                 "--measured-square-mm", "29.7"])  # fmt: skip
    assert result.exit_code == 0, result.output
    spec = BoardSpec.load(tmp_path / "board.json")
    assert spec.square_m == pytest.approx(0.0297) and spec.marker_m == pytest.approx(0.022 * 0.99)
    png = tmp_path / "b.png"
    result = runner.invoke(app, ["calibrate", "board", "--out", str(png), "--dpi", "150"])
    assert result.exit_code == 0, result.output
    assert Image.open(png).info["dpi"][0] == pytest.approx(150, rel=0.01)


def test_calibrate_board_refuses_other_suffixes(tmp_path):
    result = runner.invoke(app, ["calibrate", "board", "--out", str(tmp_path / "b.svg")])
    assert result.exit_code == 1
    assert "expected --out to end in .pdf or .png" in result.output
    assert not (tmp_path / "b.json").exists()
