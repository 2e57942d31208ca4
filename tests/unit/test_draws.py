"""firmware_sim's block draws: reproducible from the seed, the right distribution."""

from __future__ import annotations

import numpy as np

from firmware_sim.draws import Draws


def test_same_seed_same_stream_across_block_boundaries() -> None:
    a = Draws(np.random.default_rng(7), "normal", (3, 4), block=5)
    b = Draws(np.random.default_rng(7), "normal", (3, 4), block=5)
    xs = np.array([a.array().copy() for _ in range(12)])
    ys = np.array([b.array().copy() for _ in range(12)])
    assert np.array_equal(xs, ys)
    assert xs.shape == (12, 3, 4) and len({float(x[0, 0]) for x in xs}) == 12


def test_distributions() -> None:
    n = Draws(np.random.default_rng(1), "normal", block=1000)
    u = Draws(np.random.default_rng(2), "uniform", block=1000)
    zs = np.array([n.scalar() for _ in range(20_000)])
    us = np.array([u.scalar() for _ in range(20_000)])
    assert abs(zs.mean()) < 0.03 and abs(zs.std() - 1.0) < 0.03
    assert us.min() >= 0.0 and us.max() < 1.0 and abs(us.mean() - 0.5) < 0.01
