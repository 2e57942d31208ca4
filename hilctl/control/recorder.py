"""What a run records per cycle: preallocated arrays, one column per quantity, units in the
column names (``cycles.csv`` is written from it)."""

from __future__ import annotations

from dataclasses import dataclass, field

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

    def __post_init__(self) -> None:
        self.data = np.full((self.capacity, len(COLUMNS)), np.nan)

    def add(self, row: tuple[float, ...]) -> None:
        if self.n == self.data.shape[0]:
            self.data = np.vstack([self.data, np.full_like(self.data, np.nan)])
        self.data[self.n] = row
        self.n += 1

    def column(self, name: str) -> np.ndarray:
        return self.data[: self.n, COLUMNS.index(name)]
