"""Find the hardware robolabel can drive: RealSense cameras, OpenNI2 devices, UR controllers.

    found = discover(robot_hosts=["192.168.1.10"])
    found["realsense"]  # ["Intel RealSense D435 serial=728612070259 (usb 3.2, fw 5.16.0.1)"]
    found["openni2"]    # ["uri=1d27/0601@2/3 (PrimeSense Carmine 1.09)"]
    found["ur"]         # ["192.168.1.10 (Connected: Universal Robots Dashboard Server)"]
    found["notes"]      # why a kind came back empty, e.g. "realsense: pyrealsense2 ... no devices"

Every probe is independent and never raises: a missing SDK, a missing runtime or an
unreachable host leaves that kind's list empty and explains it in "notes". A UR controller
counts as reachable when its dashboard server (port 29999) sends its welcome line within
`timeout_s` (0.5 s by default). Vendor SDKs are imported inside the probes.
"""

from __future__ import annotations

import socket
import time

DASHBOARD_PORT = 29999


def discover_realsense() -> tuple[list[str], list[str]]:
    """(entries, notes): one entry per connected RealSense device, via rs.context()."""
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        return [], [
            f"realsense: pyrealsense2 is not installed ({e}); pip install robolabel[realsense]"
        ]
    try:
        devices = rs.context().query_devices()
        out = []
        for d in devices:

            def info(field, d=d) -> str:
                return d.get_info(field) if d.supports(field) else ""

            extra = ", ".join(
                x
                for x in (
                    f"usb {info(rs.camera_info.usb_type_descriptor)}"
                    if info(rs.camera_info.usb_type_descriptor)
                    else "",
                    f"fw {info(rs.camera_info.firmware_version)}"
                    if info(rs.camera_info.firmware_version)
                    else "",
                )
                if x
            )
            out.append(
                f"{info(rs.camera_info.name)} serial={info(rs.camera_info.serial_number)}"
                + (f" ({extra})" if extra else "")
            )
    except Exception as e:  # the SDK can fail on USB permission problems
        return [], [f"realsense: querying devices failed ({e})"]
    notes = (
        []
        if out
        else [f"realsense: pyrealsense2 {getattr(rs, '__version__', '?')} sees no devices"]
    )
    return out, notes


def discover_openni2(
    library_path: str = "/usr/lib/x86_64-linux-gnu",
) -> tuple[list[str], list[str]]:
    """(entries, notes): URIs (and names) of OpenNI2 devices, excluding recordings and the
    Dummy test driver (see robot_io.backends.openni2.device_uris)."""
    try:
        from robot_io.backends.openni2 import device_uris, load_openni2
        from robot_io.errors import RobotIOError

        try:
            openni2 = load_openni2(library_path)
        except RobotIOError as e:
            return [], [f"openni2: {e}"]
        uris = device_uris(openni2)
        names = _openni2_names(openni2)
    except Exception as e:
        return [], [f"openni2: enumerating devices failed ({e})"]
    out = [f"uri={u}" + (f" ({names[u]})" if names.get(u) else "") for u in uris]
    notes = [] if out else [f"openni2: the OpenNI2 runtime in {library_path} sees no devices"]
    return out, notes


def _openni2_names(openni2) -> dict[str, str]:
    """uri -> "vendor name" from OpenNI2's device list (best effort)."""
    import ctypes

    from primesense import _openni2 as c_api

    pdevs = ctypes.POINTER(c_api.OniDeviceInfo)()
    count = ctypes.c_int()
    c_api.oniGetDeviceList(ctypes.byref(pdevs), ctypes.byref(count))
    try:
        out = {}
        for i in range(count.value):
            d = pdevs[i]
            uri = d.uri.decode(errors="replace")
            out[uri] = " ".join(x.decode(errors="replace") for x in (d.vendor, d.name) if x).strip()
        return out
    finally:
        c_api.oniReleaseDeviceList(pdevs)


def probe_ur(
    host: str, timeout_s: float = 0.5, port: int = DASHBOARD_PORT
) -> tuple[str | None, str]:
    """(welcome line or None, note): whether a UR dashboard server answers on host:port.

    `host` may carry a port ("127.0.0.1:29999"). Connect and the first line both must come
    within timeout_s in total.
    """
    name, p = host.split(":") if host.count(":") == 1 else (host, "")  # IPv6 without a port
    try:
        port = int(p) if p else port
    except ValueError:
        return None, f"ur: {host}: expected HOST or HOST:PORT"
    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((name, port), timeout=timeout_s) as s:
            buf = b""
            while b"\n" not in buf:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                s.settimeout(left)
                chunk = s.recv(256)
                if not chunk:
                    return None, f"ur: {name}:{port} closed the connection without a welcome line"
                buf += chunk
    except TimeoutError:
        return None, f"ur: {name}:{port} sent no dashboard welcome line within {timeout_s} s"
    except OSError as e:
        return None, f"ur: {name}:{port} unreachable ({e.strerror or e})"
    return buf.split(b"\n", 1)[0].decode(errors="replace").strip(), ""


def discover(robot_hosts: list[str], timeout_s: float = 0.5) -> dict[str, list[str]]:
    """{"realsense": [...], "openni2": [...], "ur": [...], "notes": [...]}; never raises.

    realsense: "NAME serial=S (usb U, fw F)"; openni2: "uri=U (VENDOR NAME)"; ur: "HOST
    (WELCOME LINE)" for each of robot_hosts whose dashboard answered. notes: one line per
    kind that came back empty (or host that did not answer), saying why.
    """
    notes: list[str] = []
    realsense, n = discover_realsense()
    notes += n
    openni2, n = discover_openni2()
    notes += n
    ur = []
    for host in robot_hosts:
        welcome, note = probe_ur(host, timeout_s)
        if welcome is not None:
            ur.append(f"{host} ({welcome})")
        else:
            notes.append(note)
    if not robot_hosts:
        notes.append("ur: no --robot-host given; UR controllers are probed only at given addresses")
    return {"realsense": realsense, "openni2": openni2, "ur": ur, "notes": notes}
