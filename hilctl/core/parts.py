"""Computations in parts: a generator that yields between its parts and returns its value
(``yield from``). The real-time loop advances one a part per cycle, after the cycle's command,
so that no frame waits behind a whole computation (a replan's model runs, the tissue
estimate's window, the replan's least squares); lockstep and the tests run one whole."""

from __future__ import annotations

from collections.abc import Generator
from typing import TypeVar

T = TypeVar("T")


def whole(parts: Generator[None, None, T]) -> T:
    """Run ``parts`` to its end at once; its value."""
    while True:
        try:
            next(parts)
        except StopIteration as done:
            return done.value


def in_cycles(parts: Generator[None, None, T], spread: bool) -> Generator[None, None, T]:
    """``parts`` a part per cycle (``spread``), or whole within the current cycle (no yield)."""
    if spread:
        return (yield from parts)
    return whole(parts)
