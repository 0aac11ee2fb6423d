"""PNG reads through imagecodecs give OpenCV's pixels, and label PNGs round-trip.

decode_png takes imagecodecs' libpng decoder for the kinds it returns as they are (faster
on camera frames, see datasets/atomic.py) and OpenCV for everything else; both must give
the same arrays on real frames (APC 2016, a RealSense-like arc2017 pair, a simulated
session), and bad bytes must still be refused with the file named.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
import pytest

from datasets.atomic import _decode_fast, decode_png, encode_png
from datasets.errors import SessionError

DATA = Path(__file__).resolve().parents[1] / "data"


def _cv2_decode(data: bytes, expect: str) -> np.ndarray:
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return cv2.cvtColor(arr[..., :3], cv2.COLOR_BGR2RGB) if expect == "color" else arr


def _real_pngs() -> list[tuple[Path, str]]:
    out = [(p, "color") for p in sorted((DATA / "apc2016" / "scene-0000").glob("*.color.png"))]
    out += [(p, "depth") for p in sorted((DATA / "apc2016" / "scene-0000").glob("*.depth.png"))]
    for p in sorted((DATA / "arc2017-suction").rglob("*.png")):
        arr = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        out.append((p, "color" if arr.ndim == 3 else "depth" if arr.dtype == np.uint16 else "mask"))
    return out


@pytest.mark.parametrize("path,expect", _real_pngs(), ids=lambda v: getattr(v, "name", v))
def test_real_frames_decode_to_opencvs_pixels(path, expect):
    data = path.read_bytes()
    fast = _decode_fast(data, expect)
    assert fast is not None, "imagecodecs should take this kind of PNG"
    want = _cv2_decode(data, expect)
    assert fast.dtype == want.dtype and fast.shape == want.shape
    assert np.array_equal(fast, want)
    assert np.array_equal(decode_png(data, path, expect), want)


def test_sim_session_frames_and_labels_decode_to_opencvs_pixels(tmp_path):
    from collector.runner import collect_sim_session
    from datasets.session import Session

    s = Session.open(collect_sim_session(tmp_path / "s", objects=["envelope"], grid="five"))
    for c in s.captures():
        for key in ("color", "depth", "gt_mask"):
            if key not in c.files:
                continue
            expect = "mask" if key == "gt_mask" else key
            data = (s.path / c.files[key]).read_bytes()
            assert _decode_fast(data, expect) is not None
            assert np.array_equal(decode_png(data, c.files[key], expect), _cv2_decode(data, expect))


@pytest.mark.parametrize("image", [
    np.kron(np.arange(12, dtype=np.uint8).reshape(3, 4), np.ones((160, 160), np.uint8)),
    np.random.default_rng(0).integers(0, 256, (480, 640), dtype=np.uint8),
    np.random.default_rng(1).integers(0, 3, (640, 480), dtype=np.uint8).T,  # not contiguous
    np.full((1, 1), 7, np.uint8),
])  # fmt: skip
def test_label_pngs_round_trip_through_every_decoder(image):
    from PIL import Image

    data = encode_png(image)
    assert np.array_equal(decode_png(data, "m.png", "mask"), image)
    assert np.array_equal(_cv2_decode(data, "mask"), image)
    with Image.open(io.BytesIO(data)) as im:
        im.verify()  # the chunks' CRCs and the container
    with Image.open(io.BytesIO(data)) as im:
        assert im.mode == "L" and np.array_equal(np.asarray(im), image)


def test_bad_bytes_are_refused_naming_the_file(tmp_path):
    good = encode_png(np.zeros((48, 64, 3), np.uint8))
    for bad in (good[:-5], good[: len(good) // 2], good[:40] + b"\0" * 40 + good[80:], b""):
        with pytest.raises(SessionError, match=r"^x/c\.png: not a readable PNG"):
            decode_png(bad, "x/c.png", "color")
    with pytest.raises(SessionError, match=r"x/d\.png: expected a 16-bit single-channel depth"):
        decode_png(good, "x/d.png", "depth")
    with pytest.raises(SessionError, match=r"x/c\.png: expected an 8-bit RGB PNG"):
        decode_png(encode_png(np.zeros((4, 4), np.uint16)), "x/c.png", "color")
