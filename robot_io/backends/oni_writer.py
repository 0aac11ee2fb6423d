"""Write uncompressed OpenNI2 `.oni` recordings from arrays, and list a recording's records.

The layout follows what OpenNI2's own recorder (Source/Core/OniRecorder.cpp, record
structures in OniDataRecords.h) writes, so that OpenNI2's file player (the OniFile driver)
plays it back through `openni2.Device.open_file` exactly as it would a real recording:

    file header  "NI10", format version 1.0.1.0, max timestamp, max node id   (24 bytes)
    per stream:  NODE_ADDED (name "Depth"/"Image", node type, codec "NONE", number of
                 frames, min/max timestamp, position of its seek table), then the stream
                 properties: oniRequiredFrameSize, xnIsGenerating, xnDeviceMaxDepth (depth),
                 xnSupportedMapOutputModesCount/-Modes, xnMapOutputMode, xnSupportedPixelFormats,
                 xnPixelFormat, oniPixelFormat, xnFOV, Cropping + xnCropping, Mirror + xnMirror
    per stream:  NODE_STATE_READY, NODE_DATA_BEGIN
    frames:      NEW_DATA records (timestamp in microseconds, frame id from 1, raw pixels as
                 payload; undo position = the stream's previous NEW_DATA record)
    per stream:  NODE_REMOVED, SEEK_TABLE ((frames + 1) entries; entry 0 is empty)
    END

Two properties matter for playback beyond the video mode: the player hands out no frame
for a stream without a cropping property (PlayerStream::OnNewDataCallback), and field of
view is the only geometry an OpenNI2 stream carries (`get_horizontal_fov`). Every record
header is 28 bytes, little endian: magic "NIR\\0", type, node id, size of header + fields,
payload size, undo position (u64). Pure Python + numpy; no OpenNI2 needed to write.
"""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robot_io.errors import RobotIOError

# Record types (OniDataRecords.h).
RECORD_INT_PROPERTY = 0x03
RECORD_REAL_PROPERTY = 0x04
RECORD_GENERAL_PROPERTY = 0x06
RECORD_NODE_REMOVED = 0x07
RECORD_NODE_DATA_BEGIN = 0x08
RECORD_NODE_STATE_READY = 0x09
RECORD_NEW_DATA = 0x0A
RECORD_END = 0x0B
RECORD_NODE_ADDED = 0x0D
RECORD_SEEK_TABLE = 0x0E
RECORD_NAMES = {
    RECORD_INT_PROPERTY: "INT_PROPERTY",
    RECORD_REAL_PROPERTY: "REAL_PROPERTY",
    0x05: "STRING_PROPERTY",
    RECORD_GENERAL_PROPERTY: "GENERAL_PROPERTY",
    RECORD_NODE_REMOVED: "NODE_REMOVED",
    RECORD_NODE_DATA_BEGIN: "NODE_DATA_BEGIN",
    RECORD_NODE_STATE_READY: "NODE_STATE_READY",
    RECORD_NEW_DATA: "NEW_DATA",
    RECORD_END: "END",
    0x02: "NODE_ADDED_1_0_0_4",
    0x0C: "NODE_ADDED_1_0_0_5",
    RECORD_NODE_ADDED: "NODE_ADDED",
    RECORD_SEEK_TABLE: "SEEK_TABLE",
}

# Node types and OpenNI2 pixel formats (OniCEnums.h) and their OpenNI 1 counterparts.
NODE_TYPE_DEPTH = 2
NODE_TYPE_IMAGE = 3
PIXEL_FORMAT_DEPTH_1_MM = 100
PIXEL_FORMAT_DEPTH_100_UM = 101
PIXEL_FORMAT_RGB888 = 200
_XN_PIXEL_FORMAT = {
    PIXEL_FORMAT_DEPTH_1_MM: 4,
    PIXEL_FORMAT_DEPTH_100_UM: 4,
    PIXEL_FORMAT_RGB888: 1,
}
_XN_SUPPORTED_PIXEL_FORMATS_BITS = {1: 0x01, 4: 0x08}  # bit fields of XnSupportedPixelFormats

_MAGIC = 0x0052494E  # "NIR\0"
_HEADER = struct.Struct(
    "<IIIIIQ"
)  # magic, type, node id, fields size (incl. header), payload, undo
_FILE_HEADER = struct.Struct("<4sBBHIQI")  # "NI10", version 1.0.1.0, max timestamp, max node id
_SEEK_ENTRY = struct.Struct("<QIQ")  # timestamp, configuration id, position of the NEW_DATA record
_MAX_FRAME_BYTES = 1600 * 1200 * 3  # the player's record buffer (PlayerNode::DATA_MAX_SIZE)
_CODEC_NONE = b"NONE"


@dataclass
class OniStreamData:
    """One stream to record.

    kind: "depth" or "color". frames: (N, H, W) uint16 depth in the pixel format's unit
    (1 mm or 100 um), or (N, H, W, 3) uint8 RGB. timestamps_us: (N,) increasing microseconds,
    default i * 1e6 / fps. hfov, vfov: field of view in radians (what OpenNI2 reports as
    the stream's geometry). mirror: the recorded mirroring flag.
    """

    kind: str
    frames: np.ndarray
    fps: int = 30
    hfov: float = math.radians(58.0)
    vfov: float = math.radians(45.0)
    timestamps_us: Sequence[int] | None = None
    pixel_format: int | None = None
    max_depth: int = 10000
    mirror: bool = False

    def __post_init__(self) -> None:
        self.frames = np.ascontiguousarray(self.frames)
        if self.kind == "depth":
            if self.frames.ndim != 3 or self.frames.dtype != np.uint16:
                raise RobotIOError(
                    f"expected depth frames uint16 (N, H, W), got {self.frames.dtype} {self.frames.shape}"
                )
            self.pixel_format = self.pixel_format or PIXEL_FORMAT_DEPTH_1_MM
            if self.pixel_format not in (PIXEL_FORMAT_DEPTH_1_MM, PIXEL_FORMAT_DEPTH_100_UM):
                raise RobotIOError(
                    f"expected a depth pixel format 100 or 101, got {self.pixel_format}"
                )
        elif self.kind == "color":
            if self.frames.ndim != 4 or self.frames.shape[3] != 3 or self.frames.dtype != np.uint8:
                raise RobotIOError(
                    f"expected color frames uint8 (N, H, W, 3), got {self.frames.dtype} {self.frames.shape}"
                )
            self.pixel_format = self.pixel_format or PIXEL_FORMAT_RGB888
            if self.pixel_format != PIXEL_FORMAT_RGB888:
                raise RobotIOError(
                    f"expected color pixel format RGB888 (200), got {self.pixel_format}"
                )
        else:
            raise RobotIOError(f"expected stream kind 'depth' or 'color', got {self.kind!r}")
        n = len(self.frames)
        if n == 0:
            raise RobotIOError(f"expected at least one {self.kind} frame, got none")
        if self.frames[0].nbytes > _MAX_FRAME_BYTES:
            raise RobotIOError(
                f"a {self.kind} frame of {self.frames[0].nbytes} bytes exceeds the OpenNI2 player's "
                f"{_MAX_FRAME_BYTES}-byte record buffer (1600x1200 RGB)"
            )
        if self.timestamps_us is None:
            self.timestamps_us = [round(i * 1e6 / self.fps) for i in range(n)]
        ts = [int(t) for t in self.timestamps_us]
        if len(ts) != n or any(b <= a for a, b in zip(ts, ts[1:], strict=False)) or ts[0] < 0:
            raise RobotIOError(
                f"expected {n} increasing non-negative {self.kind} timestamps (us), got {ts[:5]}..."
            )
        self.timestamps_us = ts

    @property
    def height(self) -> int:
        return int(self.frames.shape[1])

    @property
    def width(self) -> int:
        return int(self.frames.shape[2])

    @property
    def node_type(self) -> int:
        return NODE_TYPE_DEPTH if self.kind == "depth" else NODE_TYPE_IMAGE

    @property
    def node_name(self) -> str:
        return "Depth" if self.kind == "depth" else "Image"


class _Out:
    """A growing byte buffer with the record encoders of OniDataRecords.cpp."""

    def __init__(self) -> None:
        self.buf = bytearray()

    @property
    def pos(self) -> int:
        return len(self.buf)

    def record(
        self, rtype: int, node: int, fields: bytes = b"", payload: bytes = b"", undo: int = 0
    ) -> int:
        at = self.pos
        self.buf += _HEADER.pack(
            _MAGIC, rtype, node, _HEADER.size + len(fields), len(payload), undo
        )
        self.buf += fields
        self.buf += payload
        return at

    @staticmethod
    def string(s: str) -> bytes:
        b = s.encode() + b"\0"
        return struct.pack("<I", len(b)) + b

    def general(
        self, node: int, name: str, data: bytes, rtype: int = RECORD_GENERAL_PROPERTY
    ) -> int:
        return self.record(rtype, node, self.string(name) + struct.pack("<I", len(data)) + data)

    def int_prop(self, node: int, name: str, value: int) -> int:
        return self.general(
            node, name, struct.pack("<Q", value & 0xFFFFFFFFFFFFFFFF), RECORD_INT_PROPERTY
        )

    def node_added(self, s: OniStreamData, node: int, seek_table_pos: int) -> bytes:
        return self.string(s.node_name) + struct.pack(
            "<I4sIQQQ",
            s.node_type,
            _CODEC_NONE,
            len(s.frames),
            0,
            max(s.timestamps_us),
            seek_table_pos,
        )


def _stream_properties(out: _Out, s: OniStreamData, node: int) -> None:
    mode = struct.pack("<III", s.width, s.height, s.fps)
    xn_format = _XN_PIXEL_FORMAT[s.pixel_format]
    out.int_prop(node, "oniRequiredFrameSize", s.frames[0].nbytes)
    out.int_prop(node, "xnIsGenerating", 1)
    if s.kind == "depth":
        out.int_prop(node, "xnDeviceMaxDepth", s.max_depth)
    out.int_prop(node, "xnSupportedMapOutputModesCount", 1)
    out.general(node, "xnSupportedMapOutputModes", mode)
    out.general(node, "xnMapOutputMode", mode)
    out.general(
        node,
        "xnSupportedPixelFormats",
        struct.pack("<I", _XN_SUPPORTED_PIXEL_FORMATS_BITS[xn_format]),
    )
    out.int_prop(node, "xnPixelFormat", xn_format)
    out.int_prop(node, "oniPixelFormat", s.pixel_format)
    out.general(node, "xnFOV", struct.pack("<dd", s.hfov, s.vfov))
    out.int_prop(node, "Cropping", 1)
    # XnCropping: XnBool (int32) enabled, u16 x offset, y offset, x size, y size.
    out.general(node, "xnCropping", struct.pack("<iHHHH", 0, 0, 0, s.width, s.height))
    out.int_prop(node, "Mirror", 1)
    out.int_prop(node, "xnMirror", int(s.mirror))


def encode_oni(streams: Sequence[OniStreamData]) -> bytes:
    """The bytes of an uncompressed .oni holding `streams` (at most one depth, one color).

    Frames of all streams are interleaved by timestamp (depth first on ties), as a live
    recording would hold them.
    """
    kinds = [s.kind for s in streams]
    if not streams or len(set(kinds)) != len(kinds):
        raise RobotIOError(f"expected one depth and/or one color stream, got {kinds}")
    out = _Out()
    out.buf += _FILE_HEADER.pack(b"NI10", 1, 0, 1, 0, 0, len(streams))
    nodes = list(range(1, len(streams) + 1))
    added_at: dict[int, int] = {}
    for node, s in zip(nodes, streams, strict=True):
        added_at[node] = out.record(RECORD_NODE_ADDED, node, out.node_added(s, node, 0))
        _stream_properties(out, s, node)
    for node in nodes:
        out.record(RECORD_NODE_STATE_READY, node)
        out.record(RECORD_NODE_DATA_BEGIN, node, struct.pack("<IQ", 0xFFFFFFFF, 0xFFFFFFFFFFFFFFFF))
    order = sorted(
        (
            (t, s.kind != "depth", node, i)
            for node, s in zip(nodes, streams, strict=True)
            for i, t in enumerate(s.timestamps_us)
        )
    )
    positions: dict[int, list[int]] = {node: [] for node in nodes}
    by_node = dict(zip(nodes, streams, strict=True))
    for t, _, node, i in order:
        undo = positions[node][-1] if positions[node] else 0
        fields = struct.pack("<QI", t, i + 1)
        positions[node].append(
            out.record(RECORD_NEW_DATA, node, fields, by_node[node].frames[i].tobytes(), undo)
        )
    for node, s in zip(nodes, streams, strict=True):
        out.record(RECORD_NODE_REMOVED, node, undo=added_at[node])
        table = _SEEK_ENTRY.pack(0, 0, 0) + b"".join(
            _SEEK_ENTRY.pack(t, 0, p) for t, p in zip(s.timestamps_us, positions[node], strict=True)
        )
        seek_at = out.record(RECORD_SEEK_TABLE, node, payload=table)
        # Rewrite the NODE_ADDED record in place, now that the seek table's position is known
        # (the recorder does the same in onDetach); its size does not change.
        fields = out.node_added(s, node, seek_at)
        start = added_at[node] + _HEADER.size
        out.buf[start : start + len(fields)] = fields
    out.record(RECORD_END, 0)
    max_ts = max(max(s.timestamps_us) for s in streams)
    out.buf[: _FILE_HEADER.size] = _FILE_HEADER.pack(b"NI10", 1, 0, 1, 0, max_ts, len(streams))
    return bytes(out.buf)


def write_oni(path: str | os.PathLike, streams: Sequence[OniStreamData]) -> Path:
    """Write `streams` to an uncompressed .oni at `path` (temp name, fsync, rename)."""
    path = Path(path)
    data = encode_oni(streams)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def write_rgbd_oni(
    path: str | os.PathLike,
    depth: np.ndarray,
    color: np.ndarray,
    *,
    fps: int = 30,
    hfov: float = math.radians(58.0),
    vfov: float = math.radians(45.0),
    depth_unit_m: float = 0.001,
    timestamps_us: Sequence[int] | None = None,
) -> Path:
    """Write a registered RGB-D recording: depth (N, H, W) uint16 in `depth_unit_m` (0.001
    for 1 mm, 0.0001 for 100 um) and color (N, H, W, 3) uint8 RGB, same size and field of
    view, one timestamp per pair (default i * 1e6 / fps)."""
    if depth_unit_m not in (0.001, 0.0001):
        raise RobotIOError(
            f"expected depth_unit_m 0.001 (1 mm) or 0.0001 (100 um), got {depth_unit_m}"
        )
    fmt = PIXEL_FORMAT_DEPTH_1_MM if depth_unit_m == 0.001 else PIXEL_FORMAT_DEPTH_100_UM
    common = dict(fps=fps, hfov=hfov, vfov=vfov, timestamps_us=timestamps_us)
    return write_oni(
        path,
        [
            OniStreamData("depth", depth, pixel_format=fmt, **common),
            OniStreamData("color", color, **common),
        ],
    )


@dataclass(frozen=True)
class OniRecord:
    """One record as stored: type, node, where it starts, its fields and payload sizes,
    the undo position, and the decoded fields of the types this module writes."""

    type: int
    node: int
    pos: int
    fields_size: int
    payload_size: int
    undo: int
    info: dict

    @property
    def name(self) -> str:
        return RECORD_NAMES.get(self.type, f"0x{self.type:02x}")


def read_oni_records(path: str | os.PathLike) -> tuple[dict, list[OniRecord]]:
    """The file header and the records of a .oni, up to and including END.

    For inspecting a recording's layout (tests compare ours against OpenNI2's recorder);
    frame payloads are not decoded. Raises RobotIOError on a bad magic or a truncated record.
    """
    data = Path(path).read_bytes()
    if len(data) < _FILE_HEADER.size:
        raise RobotIOError(
            f"expected a .oni file header of {_FILE_HEADER.size} bytes in {path}, got {len(data)}"
        )
    ident, major, minor, maint, build, max_ts, max_node = _FILE_HEADER.unpack_from(data, 0)
    if ident != b"NI10":
        raise RobotIOError(f"expected .oni identity b'NI10' in {path}, got {ident!r}")
    header = {
        "version": (major, minor, maint, build),
        "max_timestamp": max_ts,
        "max_node_id": max_node,
    }
    records: list[OniRecord] = []
    pos = _FILE_HEADER.size
    while pos + _HEADER.size <= len(data):
        magic, rtype, node, fsize, psize, undo = _HEADER.unpack_from(data, pos)
        if magic != _MAGIC or fsize < _HEADER.size or pos + fsize + psize > len(data):
            raise RobotIOError(
                f"expected a .oni record at byte {pos} of {path}, got magic 0x{magic:08x} size {fsize}+{psize}"
            )
        f = data[pos + _HEADER.size : pos + fsize]
        info: dict = {}
        if rtype in (RECORD_INT_PROPERTY, RECORD_REAL_PROPERTY, RECORD_GENERAL_PROPERTY):
            (n,) = struct.unpack_from("<I", f, 0)
            info["name"] = f[4 : 4 + n].rstrip(b"\0").decode()
            (size,) = struct.unpack_from("<I", f, 4 + n)
            value = f[8 + n : 8 + n + size]
            if rtype == RECORD_INT_PROPERTY:
                info["value"] = struct.unpack("<Q", value)[0]
            elif rtype == RECORD_REAL_PROPERTY:
                info["value"] = struct.unpack("<d", value)[0]
            else:
                info["value"] = value
        elif rtype == RECORD_NODE_ADDED:
            (n,) = struct.unpack_from("<I", f, 0)
            info["name"] = f[4 : 4 + n].rstrip(b"\0").decode()
            nt, codec, nframes, mn, mx, seek = struct.unpack_from("<I4sIQQQ", f, 4 + n)
            info.update(
                node_type=nt, codec=codec, frames=nframes, min_ts=mn, max_ts=mx, seek_table=seek
            )
        elif rtype == RECORD_NEW_DATA:
            ts, fid = struct.unpack_from("<QI", f, 0)
            info.update(timestamp=ts, frame=fid)
        elif rtype == RECORD_SEEK_TABLE:
            p = pos + fsize
            info["entries"] = [
                _SEEK_ENTRY.unpack_from(data, p + k * _SEEK_ENTRY.size)
                for k in range(psize // _SEEK_ENTRY.size)
            ]
        records.append(OniRecord(rtype, node, pos, fsize, psize, undo, info))
        pos += fsize + psize
        if rtype == RECORD_END:
            break
    else:
        raise RobotIOError(
            f"expected an END record in {path}, reached byte {pos} of {len(data)} without one"
        )
    return header, records
