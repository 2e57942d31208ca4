"""The overshoot at the reference's jumps (hilctl.core.metrics.jump_figures): what it finds
on signals whose answer is known, and that the load cell's noise alone is no overshoot."""

from __future__ import annotations

import numpy as np
import pytest

from hilctl.core.metrics import jump_figures, reference_jumps

DT = 0.001


def _second_order(ref: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    """A second-order response to ``ref`` (x'' = wn²(r − x) − 2ζwn x', 100 substeps a
    sample: close to exact)."""
    x, v, out = 0.0, 0.0, np.empty_like(ref)
    h = DT / 100
    for k, r in enumerate(ref):
        for _ in range(100):
            v += (wn * wn * (r - x) - 2 * zeta * wn * v) * h
            x += v * h
        out[k] = x
    return out


def test_a_step_and_a_ramp_are_jumps_a_slow_drift_is_not() -> None:
    r = np.concatenate([np.zeros(100), np.full(300, -2.0), np.linspace(-2.0, 0.0, 40),
                        np.zeros(200), np.linspace(0.0, 0.2, 400)])  # fmt: skip
    assert reference_jumps(r) == [(99, 100), (400, 439)]


def test_the_overshoot_of_a_known_second_order_response() -> None:
    t = np.arange(2000) * DT
    ref = np.where(t >= 0.2, -3.0, 0.0)
    zeta = 0.5
    y = _second_order(ref, zeta, 60.0)
    expected = 100 * np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2))  # 16.3 %
    got = jump_figures(t, ref, y)
    assert got.jumps == 1
    # The 20 Hz filter takes a little of a 60 rad/s (9.5 Hz) ring's peak: within a fifth.
    assert got.overshoot_pct == pytest.approx(expected, rel=0.2)
    assert got.overshoot_raw_pct == pytest.approx(expected, rel=0.02)
    assert 50 < got.settling_ms < 300


def test_the_load_cells_noise_is_no_overshoot_on_the_filtered_force() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(16_000) * DT
    ref = np.repeat([0.0, -1.0, 0.0, -1.0], 4000)
    y = _second_order(ref, 1.0, 120.0) + rng.normal(0.0, 0.02, t.size)  # no overshoot
    got = jump_figures(t, ref, y)
    assert got.jumps == 3
    assert got.overshoot_raw_pct > 4.0  # a single sample of noise past the reference
    assert got.overshoot_pct < 1.5
    assert got.iae_n_s == pytest.approx(np.sum(np.abs(ref - y)) * DT)


def test_a_slow_cycle_rate_leaves_the_force_unfiltered_instead_of_failing() -> None:
    # A 25 Hz cycle ([drive] tick_hz = 25): a 20 Hz low-pass is past its Nyquist frequency.
    t = np.arange(200) * 0.04
    ref = np.where(t >= 2.0, -1.0, 0.0)
    y = np.where(t >= 2.04, -1.1, 0.0)  # 10 % past the reference, then held there
    got = jump_figures(t, ref, y)
    assert got.jumps == 1
    assert got.overshoot_pct == pytest.approx(10.0) == got.overshoot_raw_pct
