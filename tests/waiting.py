"""Waiting on a state, never on the clock: poll a condition with a generous overall timeout.

A test that sleeps a fixed time before it looks (or asserts that something took less than
N seconds) is a coin toss on a shared, loaded machine; a test that waits for the state it
needs fails only when that state never comes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_until(
    condition: Callable[[], T], what: str, timeout_s: float = 120.0, poll_s: float = 0.01
) -> T:
    """Call `condition` until it returns something truthy and return that; AssertionError
    naming `what` once `timeout_s` passed without it."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"waited {timeout_s} s for {what}; it never happened")
        time.sleep(poll_s)
