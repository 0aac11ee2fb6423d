"""discover(): RealSense and OpenNI2 enumeration through the real SDKs, UR dashboards probed
over TCP against small servers started here (a welcome line, silence, a refused port)."""

from __future__ import annotations

import contextlib
import socket
import threading

import pytest
from typer.testing import CliRunner

from robot_io.discovery import discover, probe_ur


class _Server:
    """A TCP server on 127.0.0.1 that sends `greeting` (or nothing) to each client; with
    `trickle`, one byte of a line that never ends every 20 ms, for as long as it runs."""

    def __init__(self, greeting: bytes | None, trickle: bool = False):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.greeting = greeting
        self.trickle = trickle
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        clients = []
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
                clients.append(conn)
                if self.greeting is not None:
                    conn.sendall(self.greeting)
            except TimeoutError:
                pass
            if self.trickle:
                for c in clients:
                    with contextlib.suppress(OSError):
                        c.sendall(b"C")
        for c in clients:
            c.close()

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.sock.close()


@pytest.fixture
def dashboard():
    s = _Server(b"Connected: Universal Robots Dashboard Server\n")
    yield f"127.0.0.1:{s.port}"
    s.close()


@pytest.fixture
def silent():
    s = _Server(None)
    yield f"127.0.0.1:{s.port}"
    s.close()


@pytest.fixture
def refused():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there any more
    return f"127.0.0.1:{port}"


def test_no_devices_gives_empty_lists_and_reasons(refused):
    found = discover(robot_hosts=[refused])
    assert set(found) == {"realsense", "openni2", "ur", "notes"}
    # This machine has no camera attached and nothing listens on `refused`.
    assert found["realsense"] == [] and found["openni2"] == [] and found["ur"] == []
    notes = "\n".join(found["notes"])
    assert "realsense:" in notes and "openni2:" in notes
    assert f"ur: {refused} unreachable" in notes


def test_a_ur_dashboard_is_found_and_silence_is_not(dashboard, silent, refused):
    found = discover(robot_hosts=[dashboard, silent, refused], timeout_s=0.5)
    assert found["ur"] == [f"{dashboard} (Connected: Universal Robots Dashboard Server)"]
    assert any(
        silent in n and "no dashboard welcome line within 0.5 s" in n for n in found["notes"]
    )


def test_probe_ur_times_out_within_its_budget(silent):
    welcome, note = probe_ur(silent, timeout_s=0.3)
    assert welcome is None and "within 0.3 s" in note


@pytest.mark.timeout(60)
def test_probe_ur_budget_is_total_not_per_read():
    """A server that keeps sending bytes of a line that never ends: a timeout per recv()
    would wait forever (the pytest timeout fails it); the budget is for the whole probe."""
    s = _Server(None, trickle=True)
    try:
        welcome, note = probe_ur(f"127.0.0.1:{s.port}", timeout_s=0.3)
    finally:
        s.close()
    assert welcome is None and "no dashboard welcome line within 0.3 s" in note


def test_probe_ur_rejects_a_bad_port():
    welcome, note = probe_ur("127.0.0.1:http")
    assert welcome is None and "HOST:PORT" in note


def test_devices_command_prints_every_kind_and_the_reasons(dashboard, refused):
    from robolabel import app

    result = CliRunner().invoke(
        app, ["devices", "--robot-host", dashboard, "--robot-host", refused]
    )
    assert result.exit_code == 0, result.output
    out = result.output
    assert "realsense: none found" in out and "openni2: none found" in out
    assert f"ur: {dashboard} (Connected: Universal Robots Dashboard Server)" in out
    assert f"note: ur: {refused} unreachable" in out
    assert "note: realsense:" in out
