"""PNG reads through imagecodecs give OpenCV's pixels, and label PNGs round-trip.

decode_png takes its own Up-filter decoder (libdeflate's inflate and a numpy add per row) for
the color, depth and label PNGs that encode_png writes, imagecodecs' libpng decoder for the other kinds
it returns as they are (faster on camera frames, see datasets/png.py) and OpenCV for
everything else; all must give the same arrays on real frames (APC 2016, a RealSense-like
arc2017 pair, a simulated session), real frames (adaptive filters) must not be taken by the
Up decoder, and bad bytes must still be refused with the file named, never decoded wrong.
"""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from datasets.errors import SessionError
from datasets.png import _decode_fast, _decode_up_filtered, decode_png, encode_png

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
    assert _decode_up_filtered(data, expect) is None, "real frames have adaptive filters"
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
            assert _decode_up_filtered(data, expect) is not None, c.files[key]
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
    assert _decode_up_filtered(data, "mask") is not None, "encode_png's masks are unfiltered"
    assert np.array_equal(decode_png(data, "m.png", "mask"), image)
    assert np.array_equal(decode_png(data, "m.png", "confidence"), image)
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


def _edge_images() -> list[np.ndarray]:
    rng = np.random.default_rng(2)
    out = []
    for dtype, top in ((np.uint8, 255), (np.uint16, 65535)):
        for shape in ((480, 640), (1, 9), (9, 1), (1, 1), (7, 13), (31, 3)):
            full = shape + (3,) if dtype == np.uint8 else shape
            out += [np.zeros(full, dtype), np.full(full, top, dtype)]
            out.append(rng.integers(0, top + 1, full, dtype=dtype))
    out.append(rng.integers(0, 65536, (640, 480), dtype=np.uint16).T)  # not contiguous
    out.append(rng.integers(0, 256, (640, 480, 3), dtype=np.uint8).transpose(1, 0, 2))
    return out


@pytest.mark.parametrize("image", _edge_images(), ids=lambda a: f"{a.dtype}{a.shape}")
def test_frames_encode_png_writes_take_the_up_decoder(image):
    expect = "color" if image.ndim == 3 else "depth"
    data = encode_png(image)
    up = _decode_up_filtered(data, expect)
    assert up is not None, "encode_png's color and depth are filtered Up"
    want = _cv2_decode(data, expect).reshape(image.shape)
    assert up.dtype == image.dtype and up.shape == image.shape and up.flags.c_contiguous
    assert np.array_equal(up, want) and np.array_equal(up, image)
    assert np.array_equal(decode_png(data, "f.png", expect), image)


def test_decoded_frames_do_not_share_the_decoders_scratch():
    first, second = _random_frame(7, "depth", 30, 40), _random_frame(8, "depth", 30, 40)
    a = decode_png(encode_png(first), "a.png", "depth")
    b = decode_png(encode_png(second), "b.png", "depth")
    c = decode_png(encode_png(first[..., None].repeat(3, 2).astype(np.uint8)), "c.png", "color")
    assert np.array_equal(a, first) and np.array_equal(b, second)
    assert not np.shares_memory(a, b) and not np.shares_memory(c, a)


def _png(width, height, bit_depth, color_type, scanlines: bytes, idat_parts=1, extra=b"") -> bytes:
    """A PNG built here, apart from datasets.atomic: the scanlines deflated by zlib,
    split over `idat_parts` IDAT chunks, `extra` chunks after IHDR."""

    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body))

    stream = zlib.compress(scanlines, 6)
    cuts = np.linspace(0, len(stream), idat_parts + 1).astype(int)
    idats = [chunk(b"IDAT", stream[a:b]) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    header = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    signature = b"\x89PNG\r\n\x1a\n"
    return signature + chunk(b"IHDR", header) + extra + b"".join(idats) + chunk(b"IEND", b"")


def _scanlines(pixels: np.ndarray, filters: list[int], bpp: int = 3) -> bytes:
    """Rows of bytes (h, row bytes) filtered row by row the way PNG defines None (0), Sub
    (1: each byte minus the one `bpp` to its left) and Up (2: minus the byte above it),
    zeros left of the first pixel and above the first row."""
    out = np.empty((pixels.shape[0], pixels.shape[1] + 1), np.uint8)
    above = np.zeros(pixels.shape[1], np.uint8)
    for i, f in enumerate(filters):
        left = np.concatenate([np.zeros(bpp, np.uint8), pixels[i, :-bpp]])
        out[i, 0] = f
        out[i, 1:] = pixels[i] - {0: 0, 1: left, 2: above}[f]
        above = pixels[i]
    return out.tobytes()


def _flipped(data: bytes, i: int, bit: int = 0x10) -> bytes:
    return data[:i] + bytes([data[i] ^ bit]) + data[i + 1 :]


def _random_frame(seed: int, expect: str, h: int, w: int, depth_top: int = 65536) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if expect == "color":
        return rng.integers(0, 256, (h, w, 3), np.uint8)
    if expect == "mask":
        return rng.integers(0, 256, (h, w), np.uint8)
    return rng.integers(0, depth_top, (h, w), np.uint16)


@pytest.mark.parametrize("expect", ["color", "depth", "mask"])
def test_a_mix_of_none_and_up_rows_decodes_right(expect):
    h, w = 12, 5
    image = _random_frame(3, expect, h, w)
    rows = (image.astype(">u2").view(np.uint8) if expect == "depth" else image).reshape(h, -1)
    filters = [2, 0, 0, 2, 2, 2, 0, 2, 0, 0, 0, 2]  # first row Up: zeros above it
    bit_depth, color_type, bpp = {"color": (8, 2, 3), "depth": (16, 0, 2), "mask": (8, 0, 1)}[
        expect
    ]
    data = _png(w, h, bit_depth, color_type, _scanlines(rows, filters, bpp), idat_parts=3)
    up = _decode_up_filtered(data, expect)
    assert up is not None and np.array_equal(up, image)
    assert np.array_equal(_cv2_decode(data, expect), image)
    assert np.array_equal(decode_png(data, "m.png", expect), image)


def test_other_filters_and_layouts_are_left_to_libpng():
    rng = np.random.default_rng(4)
    image = rng.integers(0, 256, (24, 4, 3), np.uint8)
    rows = image.reshape(24, -1)
    up = _scanlines(rows, [2] * 24)
    text = struct.pack(">I", 3) + b"tEXtk\0v" + struct.pack(">I", zlib.crc32(b"tEXtk\0v"))
    cases = {
        "a Sub first row": _png(4, 24, 8, 2, _scanlines(rows, [1] + [2] * 23)),
        "a Sub row past the first rows": _png(
            4, 24, 8, 2, _scanlines(rows, [2] * 20 + [1, 2, 0, 2])
        ),
        "an ancillary chunk": _png(4, 24, 8, 2, up, extra=text),
        "bytes after IEND": _png(4, 24, 8, 2, up) + b"\0",
    }
    for name, data in cases.items():
        assert _decode_up_filtered(data, "color") is None, name
        assert np.array_equal(_cv2_decode(data, "color"), image), name
        assert np.array_equal(decode_png(data, "c.png", "color"), image), name
    assert _decode_up_filtered(_png(2, 24, 16, 2, up), "color") is None  # 16-bit color
    assert _decode_up_filtered(_png(3, 24, 8, 6, up), "color") is None  # RGBA
    assert _decode_up_filtered(_png(4, 24, 8, 2, up), "depth") is None  # not what is expected
    assert _decode_up_filtered(_png(4, 24, 8, 2, up), "mask") is None
    assert np.array_equal(_decode_up_filtered(_png(4, 24, 8, 2, up), "color"), image)


def test_scanlines_of_the_wrong_length_are_left_to_libpng():
    image = np.arange(7 * 4 * 3, dtype=np.uint8).reshape(7, 4, 3)
    up = _scanlines(image.reshape(7, -1), [2] * 7)
    row = len(up) // 7
    assert _decode_up_filtered(_png(4, 6, 8, 2, up), "color") is None  # a row too many
    assert _decode_up_filtered(_png(4, 8, 8, 2, up), "color") is None  # a row short
    assert _decode_up_filtered(_png(4, 7, 8, 2, up[:-1]), "color") is None
    assert _decode_up_filtered(_png(4, 7, 8, 2, up[: 6 * row]), "color") is None


@pytest.mark.parametrize("expect", ["color", "depth", "mask"])
def test_damaged_up_files_are_refused_naming_the_file(expect):
    image = _random_frame(5, expect, 48, 64, depth_top=4000)
    good = encode_png(image)
    idat = good.index(b"IDAT") + 4  # the first IDAT chunk's contents
    idat_end = good.rindex(b"IEND") - 8  # the last one's CRC
    bad = {
        "cut in IDAT": good[: len(good) // 2],
        "cut before IEND": good[:-12],
        "cut in IEND": good[:-5],
        "zlib header": _flipped(good, idat),
        "inside IDAT": _flipped(good, (idat + idat_end) // 2),
        "adler32": _flipped(good, idat_end - 1),
        "IHDR width": _flipped(good, 19),
        "IHDR height": _flipped(good, 23),
        "IHDR bit depth": _flipped(good, 24),
        "IHDR CRC": _flipped(good, 30),
    }
    for name, data in bad.items():
        assert _decode_up_filtered(data, expect) is None, name
        with pytest.raises(SessionError, match=r"^x/f\.png: not a readable PNG"):
            decode_png(data, "x/f.png", expect)


@pytest.mark.parametrize("expect", ["color", "depth", "mask"])
def test_any_flipped_byte_gives_the_pixels_or_an_error_never_others(expect):
    image = _random_frame(6, expect, 5, 6)
    good = encode_png(image)
    for i in range(len(good)):
        for bit in (0x01, 0x80):
            data = _flipped(good, i, bit)
            up = _decode_up_filtered(data, expect)
            assert up is None or np.array_equal(up, image), i
            try:
                got = decode_png(data, "x/f.png", expect)
            except SessionError as e:
                assert str(e).startswith("x/f.png: "), str(e)
            else:
                assert np.array_equal(got, image), i


@pytest.mark.parametrize("expect", ["color", "depth", "mask"])
def test_without_libdeflate_zlib_ng_inflates_the_same_pixels(expect, monkeypatch):
    """Where imagecodecs has no libdeflate, the Up decoder inflates with zlib-ng: the same
    pixels, and a wrong adler32 still refused."""
    import types

    import imagecodecs

    image = _random_frame(5, expect, 48, 64, depth_top=4000)
    good = encode_png(image)
    used = []
    real = imagecodecs.zlibng_decode
    monkeypatch.setattr(imagecodecs, "DEFLATE", types.SimpleNamespace(available=False))
    monkeypatch.setattr(
        imagecodecs, "zlibng_decode", lambda *a, **k: used.append(1) or real(*a, **k)
    )
    assert np.array_equal(_decode_up_filtered(good, expect), image) and used
    adler = _flipped(good, good.rindex(b"IEND") - 9)  # the last byte of the zlib stream
    assert _decode_up_filtered(adler, expect) is None
