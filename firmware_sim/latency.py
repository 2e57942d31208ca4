"""firmware_sim's measure of the loop's latency (spec §7), at the end effector: each FBG
frame handed to the demodulator stream → the DriveCommand that answers it, in bounded
histograms per needle track."""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import numpy as np


class LatencyStamps:
    """Spec §7's latency, stamped here: an FBG frame handed to the demodulator stream →
    the DriveCommand that answers it (its FrameTick), on CLOCK_MONOTONIC. A frame not
    answered before the next one is sent is a missed cycle. Only while the drive is enabled
    (a run is under way).

    The part of it that is this node's own: ``answer_wait``, from the command's arrival at
    this host's socket (the kernel's receive stamp, CLOCK_REALTIME) to its stamp here, the
    time it waited for this node to wake, finish a tick or read the frames before it. The
    frame's side has none: it is stamped once handed to the stream.

    Memory stays bounded for a night of runs: the whole is kept as histograms of 1 µs bins
    (:data:`HISTOGRAM_US`; a later answer counts in the last bin, its time in the maximum),
    and each needle track (:meth:`new_track`) as its own summary, the last
    :data:`TRACKS_KEPT` of them."""

    HISTOGRAM_US = 100_000
    TRACKS_KEPT = 4096

    def __init__(self) -> None:
        self._sent: dict[int, float] = {}
        self._last_key: int | None = None
        self._latency = _Histogram(self.HISTOGRAM_US)
        self._wait = _Histogram(self.HISTOGRAM_US)
        self._track = _Histogram(self.HISTOGRAM_US)  # this track's latencies
        self._track_frames = self._track_missed = 0
        self.tracks: deque[dict[str, float | int]] = deque(maxlen=self.TRACKS_KEPT)
        self.frames = 0
        self.missed = 0

    def sent(self, tick_ms: int) -> None:
        key = tick_ms & 0xFFFF
        if self._last_key is not None and self._last_key in self._sent:
            self.missed += 1  # the previous frame got no command before this one
            self._track_missed += 1
            del self._sent[self._last_key]
        self._sent[key] = time.monotonic()
        self._last_key = key
        self.frames += 1
        self._track_frames += 1

    def pause(self) -> None:
        """The run ended: the last frame is not a missed cycle."""
        self._sent.clear()
        self._last_key = None

    def answered(self, frame_tick: int, arrived_s: float | None = None) -> None:
        """The command answering ``frame_tick`` is here; ``arrived_s``: when it reached
        this host's socket (CLOCK_REALTIME; None where the bus does not say)."""
        t = self._sent.pop(frame_tick, None)
        if t is not None:
            latency = time.monotonic() - t
            self._latency.add(latency)
            self._track.add(latency)
            if arrived_s is not None:
                wait = time.time() - arrived_s
                if 0.0 <= wait < 1.0:  # a stamp of this clock (not a bus's own counter)
                    self._wait.add(wait)

    @property
    def answer_waits(self) -> int:
        return self._wait.n

    def new_track(self) -> None:
        """A fresh needle track: the last one's summary is kept (if it had frames)."""
        if self._track_frames:
            self.tracks.append(
                {"frames": self._track_frames, "answered": self._track.n,
                 "missed_cycles": self._track_missed, **self._track.summary("latency")}
            )  # fmt: skip
        self._track = _Histogram(self.HISTOGRAM_US)
        self._track_frames = self._track_missed = 0

    def summary(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "answered": self._latency.n,
            "missed_cycles": self.missed,
            **self._latency.summary("latency"),
            **self._wait.summary("answer_wait"),
        }

    def by_track(self) -> list[dict[str, float | int]]:
        """Each track's summary, the current one's too (it may not be over)."""
        self.new_track()
        return list(self.tracks)


class _Histogram:
    """Times in 1 µs bins up to ``bins`` µs, their count and their maximum."""

    def __init__(self, bins: int) -> None:
        self.counts = np.zeros(bins, dtype=np.int64)
        self.n = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        self.counts[min(int(seconds * 1e6), len(self.counts) - 1)] += 1
        self.n += 1
        self.max_s = max(self.max_s, seconds)

    def quantile_us(self, p: float) -> float:
        """The bin (µs) of the ``p`` quantile (the same rank a sorted list gives)."""
        if not self.n:
            return math.nan
        rank = min(self.n - 1, int(p * self.n))
        return float(np.searchsorted(np.cumsum(self.counts), rank, side="right"))

    def summary(self, name: str) -> dict[str, float]:
        return {
            f"{name}_us_p50": self.quantile_us(0.5),
            f"{name}_us_p99": self.quantile_us(0.99),
            f"{name}_us_max": self.max_s * 1e6 if self.n else math.nan,
        }
