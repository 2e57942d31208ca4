"""The live view: the recorder process's Foxglove WebSocket server (``[live]`` of the
daemon), serving the same topics as ``run.mcap``, decimated, read-only.

A message is handed to the server's thread through a bounded queue that drops when full, so
that a slow or vanished viewer only ever costs the recorder a dropped message, never the
run anything."""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any

import foxglove

from hilctl.recording import topics

#: The messages waiting for the server's thread, all topics together.
LIVE_QUEUE = 512


class Live:
    """The server, at ``rate_hz`` per topic (events always pass)."""

    def __init__(self, host: str, port: int, rate_hz: float) -> None:
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name="hilctl", host=host, port=port, context=self.context
        )
        self.port = self.server.port
        self.period_s = 1.0 / rate_hz
        self.channels = topics.channels(self.context)
        self._last: dict[str, float] = {}
        self.queue: deque[tuple[str, Any, int]] = deque()
        self.dropped = 0
        self._wake = threading.Event()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    def offer(self, topic: str, t_s: float, payload: Any, log_time: int) -> None:
        """Pass a message on if ``topic`` has had none for a period (wall clock: a lockstep
        run goes faster than real time, a viewer does not). Events always pass."""
        now = time.monotonic()
        if now - self._last.get(topic, -math.inf) < self.period_s and topic != topics.EVENTS:
            return
        self._last[topic] = now
        if len(self.queue) >= LIVE_QUEUE:
            self.dropped += 1
            return
        self.queue.append((topic, payload, log_time))
        self._wake.set()

    def new_run(self) -> None:
        self._last.clear()

    def _run(self) -> None:
        while not self._stop:
            self._wake.wait(0.1)
            self._wake.clear()
            while self.queue:
                topic, payload, log_time = self.queue.popleft()
                self.channels[topic].log(payload, log_time=log_time)

    def close(self) -> None:
        self._stop = True
        self._wake.set()
        self._thread.join(timeout=2.0)
        self.server.stop()
