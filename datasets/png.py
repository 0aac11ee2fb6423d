"""PNG files of the session archive: frames (8-bit RGB colour, 16-bit depth) and labels
(8-bit masks, confidence), encoded fast and decoded with checks.

Colour and depth are written with every row filtered Up, which `decode_png` undoes after
libdeflate's inflate faster than libpng decodes the adaptive filters other writers choose;
masks and confidence maps are written unfiltered and read back the same way. Any other
PNG (a real dataset's, an archive written before) goes to libpng or OpenCV. A damaged
file is refused with a SessionError naming it, never decoded to other pixels.
"""

from __future__ import annotations

import struct
import threading
import zlib
from pathlib import Path

import cv2
import numpy as np

from datasets.atomic import atomic_write_bytes, sha256_bytes
from datasets.errors import SessionError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_FILTER_NONE, _FILTER_UP = 0, 2  # PNG's per-row filter types: as is; plus the row above


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))


def _png_bytes(width: int, height: int, bit_depth: int, color_type: int, idat: bytes) -> bytes:
    """The three chunks around a zlib stream of filtered rows (no interlace)."""
    header = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    return PNG_SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def _encode_gray8_zlibng(image: np.ndarray) -> bytes | None:
    """An 8-bit gray PNG (rows unfiltered) whose pixels zlib-ng deflates at level 2; None
    without imagecodecs. No PNG library at hand links zlib-ng (OpenCV's, libpng's and
    libspng's encoders all take 0.4-0.6 ms per 640x480 mask in zlib), and zlib-ng takes
    0.2 ms for files a tenth larger: the container around it is three chunks."""
    try:
        import imagecodecs
    except ImportError:
        return None
    h, w = image.shape
    rows = np.zeros((h, w + 1), np.uint8)  # each row: filter type 0 (none), then its pixels
    rows[:, 1:] = image
    idat = imagecodecs.zlibng_encode(rows, level=2)  # a zlib stream, as PNG's IDAT wants
    return _png_bytes(w, h, 8, 0, idat)


def _encode_depth16_up_zlibng(image: np.ndarray) -> bytes | None:
    """A 16-bit gray PNG, every row filtered Up, deflated by zlib-ng at level 4; None
    without imagecodecs. Of the Up-filtered writers measured on 640x480 depth it gives the
    smallest files (sim frames 315 kB, APC 2016 193 kB, against 317 and 200 for OpenCV's
    Up + RLE) and the fastest to decode (about 15% faster through _decode_up_filtered).
    """
    try:
        import imagecodecs
    except ImportError:
        return None
    h, w = image.shape
    be = image.astype(">u2", order="C").view(np.uint8).reshape(h, 2 * w)  # PNG is big-endian
    rows = np.empty((h, 2 * w + 1), np.uint8)
    rows[:, 0] = _FILTER_UP
    rows[0, 1:] = be[0]  # the row above the first is zeros
    np.subtract(be[1:], be[:-1], out=rows[1:, 1:])  # uint8: modulo 256, as PNG's filters
    return _png_bytes(w, h, 16, 0, imagecodecs.zlibng_encode(rows, level=4))


def _encode_zlibng(image: np.ndarray) -> bytes | None:
    """A single-channel image written by hand around zlib-ng (8-bit and 16-bit gray), or
    None for other kinds and without imagecodecs (OpenCV writes those)."""
    if image.dtype == np.uint8:
        return _encode_gray8_zlibng(np.ascontiguousarray(image))
    if image.dtype == np.uint16:
        return _encode_depth16_up_zlibng(image)
    return None


def encode_png(image: np.ndarray, compression: int = 1) -> bytes:
    """Lossless PNG bytes of uint8 (H, W), (H, W, 3) RGB, or uint16 (H, W) images.

    Color and depth have every row filtered Up (each byte minus the one above it), which
    _decode_up_filtered undoes with one numpy add per row after libdeflate's inflate. Against
    the adaptive filters written before (libpng's choice, decoded by libpng), measured on
    640x480 frames: color decodes in 3.9 ms against 4.9 (sim) and 4.0 against 6.2 (APC
    2016 frames), depth in 2.4 against 4.0 and 1.8 against 4.3; a frame in 0.7x (sim) and
    0.55x (APC) the time. Color files are 12-16% bigger (sim 497 kB against 442, APC 513
    against 443), depth files 1% smaller to 2% bigger (sim 315 kB against 319, APC 193
    against 189); both are written faster (color 12.5 ms against 21.5, depth 8-14 against
    15). Color keeps zlib's RLE strategy: with Up it is smaller than the default (sim 497
    kB against 556), and rows deflated by hand with zlib-ng were bigger on sim frames (525
    kB) and at most 2% smaller on APC ones, for no faster decode. Depth is written by
    _encode_depth16_up_zlibng, or by OpenCV with Up and RLE without imagecodecs or at
    another compression level.
    8-bit single-channel images (masks, confidence: flat regions) are written unfiltered
    and deflated by zlib-ng (_encode_gray8_zlibng: 0.2 ms for a 640x480 mask against 0.45
    for OpenCV's RLE without filters, and 1.9 for libpng's adaptive filter search); OpenCV
    writes them when imagecodecs is missing, or when asked for another compression level.
    """
    if image.ndim == 2 and compression == 1:
        data = _encode_zlibng(image)
        if data is not None:
            return data
    params = [cv2.IMWRITE_PNG_COMPRESSION, compression]
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        params += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
    elif image.dtype == np.uint16:
        params += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
    elif image.dtype == np.uint8:
        params += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    ok, buf = cv2.imencode(".png", image, params)
    if not ok:
        raise SessionError(f"could not encode a {image.dtype} {image.shape} image as PNG")
    return buf.tobytes()


def write_png(path: Path, image: np.ndarray) -> str:
    """Write a PNG atomically; return its sha256."""
    data = encode_png(image)
    atomic_write_bytes(path, data)
    return sha256_bytes(data)


# (PNG color type, bit depth) that imagecodecs decodes to what each `expect` wants
_FAST_PNG = {
    "color": {(2, 8), (6, 8)},
    "depth": {(0, 16)},
    "mask": {(0, 8)},
    "confidence": {(0, 8)},
}
# (bit depth, PNG color type, bytes per pixel) that _decode_up_filtered reads for `expect`
_UP_PNG = {"color": (8, 2, 3), "depth": (16, 0, 2), "mask": (8, 0, 1), "confidence": (8, 0, 1)}
_UP_MAX_BYTES = 1 << 28  # bigger images (no camera's) go to libpng, which has its own limits
_IEND = _chunk(b"IEND", b"")
_PEEK_ROWS = 16  # libpng's adaptive filters show by then (tests/data's frames: by row 15)
_SCRATCH_KEEP = 1 << 26  # scratch buffers up to this size are kept for the next decode
_scratch = threading.local()


def _scratch_bytes(name: str, size: int) -> np.ndarray:
    """`size` bytes of this thread's buffer `name`, reused from one decode to the next: a
    fresh 1-2 MB of scratch per frame costs ~500 page faults when the allocator hands the
    memory back each time, a third of the Up decoder's time."""
    buf = getattr(_scratch, name, None)
    if buf is None or buf.size < size:
        buf = np.empty(size, np.uint8)
        if size <= _SCRATCH_KEEP:
            setattr(_scratch, name, buf)
    return buf[:size]


def _png_header(data: bytes) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, color type) of a non-interlaced PNG whose IHDR chunk is
    whole and matches its CRC, else None: the fast path must not trust a damaged size."""
    if len(data) < 33 or data[:8] != PNG_SIGNATURE or data[8:16] != b"\0\0\0\x0dIHDR":
        return None
    if zlib.crc32(data[12:29]) != struct.unpack_from(">I", data, 29)[0]:
        return None
    w, h, bit_depth, color_type, method, filtering, interlace = struct.unpack_from(
        ">IIBBBBB", data, 16
    )
    if w == 0 or h == 0 or (method, filtering, interlace) != (0, 0, 0):
        return None
    return w, h, bit_depth, color_type


def _png_idat(data: bytes) -> list[memoryview] | None:
    """The contents of the IDAT chunks (the zlib stream, in parts), for a PNG that is
    IHDR, IDATs and IEND at the very end and nothing else; None for any other layout
    (ancillary chunks, a palette, bytes after IEND), which libpng reads. The IDAT CRCs are
    not checked: the zlib stream's adler32 covers the pixels."""
    end = len(data) - len(_IEND)
    if end < 33 or data[end:] != _IEND:
        return None
    view, parts, pos = memoryview(data), [], 33
    while pos < end:
        if pos + 12 > end:
            return None
        n, tag = struct.unpack_from(">I4s", data, pos)
        if tag != b"IDAT" or pos + 12 + n > end:
            return None
        parts.append(view[pos + 8 : pos + 8 + n])
        pos += 12 + n
    return parts or None


def _joined(parts: list[memoryview]) -> memoryview | np.ndarray:
    """The parts as one buffer to inflate: the one part itself, or this thread's scratch."""
    if len(parts) == 1:
        return parts[0]
    stream = _scratch_bytes("stream", sum(len(p) for p in parts))
    at = 0
    for part in parts:
        stream[at : at + len(part)] = part
        at += len(part)
    return stream


def _inflate_head(parts: list[memoryview], n: int) -> bytes:
    """The first `n` bytes the zlib stream in `parts` inflates to (fewer if it is shorter),
    inflating no further; raises zlib.error for a stream zlib refuses."""
    inflate, head = zlib.decompressobj(), b""
    for part in parts:
        head += inflate.decompress(part, n - len(head))
        if len(head) == n:
            break
    return head


def _starts_none_or_up(parts: list[memoryview], row_bytes: int) -> bool:
    """Whether the first rows of the stream are all filtered None or Up, checked on the
    first two rows (libpng's adaptive filters mostly show there: Sub for the first row),
    then on the first _PEEK_ROWS. Inflating just those (zlib, 0.01-0.15 ms) spares a file
    with Sub, Average or Paeth rows a whole inflate before libpng decodes it anyway. False
    for a stream zlib refuses too (libpng then words the error)."""
    for rows in (2, _PEEK_ROWS):
        try:
            head = _inflate_head(parts, (rows - 1) * (row_bytes + 1) + 1)
        except zlib.error:
            return False
        filters = np.frombuffer(head, np.uint8)[:: row_bytes + 1]
        if not ((filters == _FILTER_NONE) | (filters == _FILTER_UP)).all():
            return False
    return True


def _unfilter_up(rows: np.ndarray, out: np.ndarray) -> bool:
    """Write into `out` (h, row bytes) the pixel bytes of inflated scanlines `rows` (h,
    1 + row bytes: each row's filter type, then its bytes) when every row is filtered
    None (taken as is) or Up (plus the row above as reconstructed; zeros above the first);
    False if any row uses another filter (Sub, Average, Paeth: libpng's adaptive choice).
    One numpy add per row: cumsum along the rows is several times slower."""
    filters = rows[:, 0]
    pixels = rows[:, 1:]
    if not filters.any():  # all None (masks): one copy
        out[...] = pixels
        return True
    if not ((filters == _FILTER_NONE) | (filters == _FILTER_UP)).all():
        return False
    for i, f in enumerate(filters.tolist()):
        if f == _FILTER_UP and i > 0:
            np.add(pixels[i], out[i - 1], out=out[i])  # uint8: modulo 256, as PNG's filters
        else:
            out[i] = pixels[i]
    return True


def _inflate(stream: memoryview | np.ndarray, out: np.ndarray) -> np.ndarray:
    """The zlib stream inflated into `out` (its size known from the IHDR), the adler32
    checked: libdeflate, which inflates a whole buffer at once, faster than zlib-ng's
    streaming inflate (640x480 frames of the bench archive, one core: colour 2.65 against
    3.01 ms, depth 1.15 against 1.47); zlib-ng where imagecodecs has no libdeflate.
    Raises for a corrupt stream or one longer than `out`."""
    import imagecodecs

    if imagecodecs.DEFLATE.available:
        return imagecodecs.deflate_decode(stream, out=out)
    return imagecodecs.zlibng_decode(stream, out=out)


def _decode_up_filtered(data: bytes, expect: str) -> np.ndarray | None:
    """Color (8-bit RGB), depth (16-bit gray), mask and confidence (8-bit gray) PNGs whose
    rows are all filtered None or Up, as encode_png writes them: _inflate inflates the IDAT
    stream (it must give exactly the scanlines the IHDR sizes) and _unfilter_up undoes the
    filter, faster than libpng (figures in encode_png; a 640x480 mask in 0.11 ms against
    libpng's 0.85). None for any other PNG, for damaged bytes and without
    imagecodecs: the libpng or OpenCV path then decodes it, or words the error."""
    if expect not in _UP_PNG:
        return None
    header = _png_header(data)
    bit_depth, color_type, bpp = _UP_PNG[expect]
    if header is None or header[2:] != (bit_depth, color_type):
        return None
    w, h = header[:2]
    row_bytes = w * bpp
    size = h * (row_bytes + 1)
    parts = _png_idat(data) if size <= _UP_MAX_BYTES else None
    if parts is None or not _starts_none_or_up(parts, row_bytes):
        return None
    try:
        raw = _inflate(_joined(parts), _scratch_bytes("rows", size))
    except Exception:  # no imagecodecs, or a corrupt or too long stream (DeflateError)
        return None
    if len(raw) != size:
        return None
    if expect == "depth":
        out = _scratch_bytes("depth", h * row_bytes).reshape(h, row_bytes)
    else:
        out = np.empty((h, row_bytes), np.uint8)  # the returned pixels
    if not _unfilter_up(raw.reshape(h, row_bytes + 1), out):
        return None
    if expect == "depth":
        return out.view(">u2").astype(np.uint16)  # PNG's samples are big-endian
    return out.reshape(h, w, 3) if expect == "color" else out


def _decode_fast(data: bytes, expect: str) -> np.ndarray | None:
    """The Up-filtered color and depth that encode_png writes through _decode_up_filtered;
    else imagecodecs' libpng decoder, for the PNG kinds that decode to `expect` as they are
    (8-bit RGB/RGBA, 16-bit gray, 8-bit gray, read from the IHDR chunk) and that end in
    their IEND chunk (libpng would decode a file cut after its pixels, OpenCV refuses it);
    None for any other, when imagecodecs is not installed or when it refuses the bytes (cv2
    then decodes them and words the error). On camera frames libpng takes ~76 % of OpenCV's
    CPU time for color and ~90 % for 16-bit depth, for the same pixels
    (tests/datasets/test_png_codec.py)."""
    arr = _decode_up_filtered(data, expect)
    if arr is not None:
        return arr
    if len(data) < 45 or data[12:16] != b"IHDR" or data[-8:-4] != b"IEND":
        return None
    if (data[25], data[24]) not in _FAST_PNG.get(expect, ()):
        return None
    try:
        import imagecodecs
    except ImportError:
        return None
    try:
        arr = imagecodecs.png_decode(data)
    except Exception:  # imagecodecs.PngError and friends: let cv2 have its say
        return None
    if expect == "color":
        return np.ascontiguousarray(arr[..., :3]) if arr.shape[2] == 4 else arr
    return arr


def decode_png(data: bytes, source: Path | str, expect: str) -> np.ndarray:
    """Decode PNG bytes; `expect` is "color" (uint8 RGB), "depth" (uint16) or "mask" / "confidence" (uint8)."""
    arr = _decode_fast(data, expect)
    if arr is not None:
        return arr
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if arr is None:
        raise SessionError(f"{source}: not a readable PNG (truncated or corrupt)")
    if expect == "color":
        if arr.ndim != 3 or arr.dtype != np.uint8:
            raise SessionError(f"{source}: expected an 8-bit RGB PNG, got {arr.dtype} {arr.shape}")
        return cv2.cvtColor(arr[..., :3], cv2.COLOR_BGR2RGB)
    if expect == "depth":
        if arr.ndim != 2 or arr.dtype != np.uint16:
            raise SessionError(
                f"{source}: expected a 16-bit single-channel depth PNG, got {arr.dtype} {arr.shape}"
            )
        return arr
    if arr.ndim != 2 or arr.dtype != np.uint8:
        raise SessionError(
            f"{source}: expected an 8-bit single-channel PNG, got {arr.dtype} {arr.shape}"
        )
    return arr


def read_png(path: Path, expect: str) -> np.ndarray:
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SessionError(f"{path}: file is missing") from None
    return decode_png(data, path, expect)


def depth_to_png16(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """float32 meters -> uint16 units of depth_scale; out-of-range values become 0 (no return)."""
    units = np.round(depth_m.astype(np.float64) / depth_scale)
    units[(units < 0) | (units > 65535) | ~np.isfinite(units)] = 0
    return units.astype(np.uint16)


def png16_to_depth(units: np.ndarray, depth_scale: float) -> np.ndarray:
    depth = units.astype(np.float32)
    depth *= np.float32(depth_scale)  # in place: the same float32 product, one array less
    return depth
