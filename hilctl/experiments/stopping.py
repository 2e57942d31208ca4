"""SIGINT and SIGTERM as a request to stop, while a block runs: a session's, a session
worker's, a study's. The request is a reason that the runs ask for (``stop()``), never an
exception raised wherever the signal lands (landing while a run's files were being written,
one would leave the run without its meta.json)."""

from __future__ import annotations

import signal
from types import FrameType
from typing import Any

#: The signals that ask a run to stop.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    """``with StopSignals() as stop:`` … ``stop()`` is "" until SIGINT or SIGTERM comes, then
    the signal's name. The previous handlers again after the block, however it ends."""

    def __init__(self) -> None:
        self.reason = ""
        self._previous: dict[int, Any] = {}

    def __call__(self) -> str:
        return self.reason

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.reason = self.reason or signal.Signals(signum).name

    def __enter__(self) -> StopSignals:
        self.reason = ""
        self._previous = {sig: signal.signal(sig, self._on_signal) for sig in STOP_SIGNALS}
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous = {}
