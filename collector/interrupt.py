"""Ctrl-C during a capture: the capture finishes (or is dropped whole), then the run stops.

Inside `guard.capture()` a first SIGINT only sets a flag: the move, the read, the checks
and the journal line of the capture in progress complete, and the runner stops after it
with a clear line (CollectionInterrupted). A second SIGINT raises KeyboardInterrupt at
once: the capture is dropped whole, since its journal line is written last. Outside a
capture (operator prompts) Ctrl-C behaves as usual. Signals can only be caught in the main
thread; elsewhere the guard does nothing.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

from datasets.errors import SessionError


class CollectionInterrupted(SessionError):
    """The operator pressed Ctrl-C; every journaled capture is whole, resume continues."""


class InterruptGuard:
    def __init__(self) -> None:
        self.requested = False

    @contextlib.contextmanager
    def capture(self) -> Iterator[None]:
        """Defer a first Ctrl-C until the block (one capture) is over."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def on_sigint(signum: int, frame: Any) -> None:
            if self.requested:  # the second Ctrl-C: drop the capture whole
                raise KeyboardInterrupt
            self.requested = True

        previous = signal.signal(signal.SIGINT, on_sigint)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, previous)
