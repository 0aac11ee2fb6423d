"""Reconnect a device that dropped out: disconnect, then connect again with retries.

A camera unplugged for a moment, a USB hub reset, a controller rebooting: connect() fails
for a while, then works. `reconnect` tries `attempts` times, waiting `backoff_s`, doubled
after each failure (at most `max_backoff_s`), and raises ConnectionLostError naming every
failure when none worked. Drivers never sleep or retry on their own; the collector calls
this.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable

from robot_io.devices import Device
from robot_io.errors import ConnectionLostError, RobotIOError


def reconnect(
    device: Device,
    attempts: int = 5,
    backoff_s: float = 0.5,
    max_backoff_s: float = 8.0,
    sleep: Callable[[float], None] = time.sleep,
) -> int:
    """Disconnect `device` and connect it again; returns how many connects it took."""
    if attempts < 1:
        raise RobotIOError(f"expected reconnect attempts >= 1, got {attempts}")
    with contextlib.suppress(Exception):
        device.disconnect()
    failures: list[str] = []
    wait = backoff_s
    for attempt in range(1, attempts + 1):
        try:
            device.connect()
            return attempt
        except RobotIOError as e:
            failures.append(f"attempt {attempt}: {e}")
            with contextlib.suppress(Exception):
                device.disconnect()
        if attempt < attempts:
            sleep(wait)
            wait = min(wait * 2.0, max_backoff_s)
    raise ConnectionLostError(
        f"{device!r} did not come back after {attempts} reconnect attempts ("
        + "; ".join(failures)
        + ")"
    )
