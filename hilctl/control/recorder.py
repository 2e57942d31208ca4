"""What a run records per cycle: preallocated arrays, one column per quantity, units in the
column names (``cycles.csv`` is written from it)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

COLUMNS = (
    "time_s",
    "depth_mm",
    "tip_estimate_mm",
    "tip_true_mm",
    "tip_planned_mm",
    "f_star_n",
    "force_reference_n",
    "force_measured_n",
    "command_mm",
    "k_i",
    "k_p",
    "k_d",
)


@dataclass
class Recorder:
    """Per-cycle data in preallocated arrays (grown by doubling if ever needed)."""

    capacity: int
    data: np.ndarray = field(init=False)
    n: int = 0
    #: The recording's shared rows (:mod:`hilctl.recording`), when the run is recorded: the
    #: rows are written there and their count published, nothing more per cycle.
    shared: Any = None

    def __post_init__(self) -> None:
        self.data = np.full((self.capacity, len(COLUMNS)), np.nan)

    def share(self, rings: Any) -> None:
        """Keep the rows in ``rings.cycles`` from now on (the rows so far copied there), and
        tell ``rings.publish_cycles`` of each new one."""
        rows = rings.cycles
        rows[: self.n] = self.data[: self.n]
        self.data, self.shared = rows, rings
        if self.n:
            rings.publish_cycles(self.n)

    def unshare(self) -> None:
        """The rows back in this process's own memory (before the recording's map closes)."""
        if self.shared is not None or not self.data.flags.owndata:
            self.data = np.array(self.data)
            self.shared = None

    def add(self, row: tuple[float, ...]) -> None:
        if self.n == self.data.shape[0]:
            # Full: a private copy, twice the size; the recording keeps what it had.
            self.data = np.vstack([self.data, np.full_like(self.data, np.nan)])
            self.shared = None
        self.data[self.n] = row
        self.n += 1
        if self.shared is not None:
            self.shared.publish_cycles(self.n)

    def column(self, name: str) -> np.ndarray:
        return self.data[: self.n, COLUMNS.index(name)]


@dataclass
class SeedTally:
    """The tip as the insertion passes each planned seed depth: the estimate's distance
    from the seed's lateral target, and the truth's where the run has a truth."""

    depths_mm: list[float]
    lateral_mm: float
    estimate_errors_mm: list[float] = field(default_factory=list)
    true_errors_mm: list[float] = field(default_factory=list)
    _next: int = 0

    def passed(self, depth_mm: float, tip_mm: float, true_tip_mm: float | None) -> None:
        """The cycle at ``depth_mm``: every seed depth reached is tallied, once."""
        while self._next < len(self.depths_mm) and depth_mm >= self.depths_mm[self._next] - 1e-9:
            self._next += 1
            self.estimate_errors_mm.append(abs(tip_mm - self.lateral_mm))
            if true_tip_mm is not None:
                self.true_errors_mm.append(abs(true_tip_mm - self.lateral_mm))
