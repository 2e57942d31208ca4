"""SIGINT and SIGTERM as a request to stop, while a block runs: a session's, a study's."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def on_stop_signals(handler: Callable[[int], None]) -> Iterator[None]:
    """``handler(signum)`` on SIGINT and SIGTERM while the block runs; the previous handlers
    again after it, however it ends."""
    old = {
        sig: signal.signal(sig, lambda signum, frame: handler(signum))
        for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        yield
    finally:
        for sig, previous in old.items():
            signal.signal(sig, previous)
