"""Random draws served from pre-drawn blocks.

A numpy ``Generator`` call costs the same whatever its size, and the plant draws a few values
every 1 ms tick. :class:`Draws` takes them ``block`` at a time, which is the same
distribution and just as reproducible from the seed (the stream is consumed in another order
than one call per draw, so the values differ from per-draw calls).
"""

from __future__ import annotations

from typing import Literal

import numpy as np


class Draws:
    """Standard normal or uniform [0, 1) draws of ``shape`` each, ``block`` at a time."""

    def __init__(
        self,
        rng: np.random.Generator,
        kind: Literal["normal", "uniform"],
        shape: tuple[int, ...] = (),
        block: int = 1024,
    ) -> None:
        self.rng = rng
        self.kind = kind
        self.shape = shape
        self.block = block
        self._buf = np.empty((0, *shape))
        self._i = 0

    def _refill(self) -> None:
        size = (self.block, *self.shape)
        if self.kind == "normal":
            self._buf = self.rng.standard_normal(size)
        else:
            self._buf = self.rng.random(size)
        self._i = 0

    def array(self) -> np.ndarray:
        """The next draw as an array of ``shape`` (a view: copy it to keep it)."""
        if self._i == self._buf.shape[0]:
            self._refill()
        out = self._buf[self._i]
        self._i += 1
        return out

    def scalar(self) -> float:
        """The next draw of a scalar stream (``shape == ()``)."""
        if self._i == self._buf.shape[0]:
            self._refill()
        out = float(self._buf[self._i])
        self._i += 1
        return out
