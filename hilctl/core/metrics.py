"""Control-performance metrics (numerical core, no I/O).

Per step change of the reference: overshoot (% of the step), rise time (10 → 90 %), settling
time (last entry into a ±2 % band, or ±0.05 N, whichever is wider). Over the whole run: IAE,
ISE, ITAE (time from each step), control effort Σu²·dt, total variation Σ|Δu|, chattering
(sign changes of Δu per second, ignoring |Δu| below a dead band).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: A reference change smaller than this (N) is not a step.
STEP_THRESHOLD_N = 0.05
#: Settling band: the larger of this fraction of the step and SETTLE_ABS_N.
SETTLE_FRACTION = 0.02
SETTLE_ABS_N = 0.05
#: |Δu| below this (mm) does not count as a direction change for chattering.
CHATTER_DEADBAND_MM = 1e-4


@dataclass(frozen=True)
class StepMetrics:
    time_s: float
    size_n: float
    overshoot_pct: float
    rise_time_s: float
    settling_time_s: float


@dataclass(frozen=True)
class RunMetrics:
    steps: tuple[StepMetrics, ...]
    iae: float
    ise: float
    itae: float
    control_effort: float
    total_variation: float
    chattering_per_s: float
    overshoot_pct: float  # the mean over steps
    settling_time_s: float  # the mean over steps that settled
    tracking_rms_n: float


def step_changes(reference: FloatArray, threshold: float = STEP_THRESHOLD_N) -> NDArray[np.intp]:
    """Indices k where reference[k] differs from reference[k−1] by more than ``threshold``."""
    d = np.abs(np.diff(reference))
    return np.flatnonzero(d > threshold) + 1


def _step_metrics(t: FloatArray, r: FloatArray, y: FloatArray, k0: int, k1: int) -> StepMetrics:
    before = r[k0 - 1]
    target = r[k0]
    size = target - before
    seg_t = t[k0:k1] - t[k0]
    seg = (y[k0:k1] - before) / size  # 0 → 1 for a perfect step response
    peak = float(seg.max()) if seg.size else 0.0
    overshoot = max(0.0, peak - 1.0) * 100.0
    above10 = np.flatnonzero(seg >= 0.1)
    above90 = np.flatnonzero(seg >= 0.9)
    rise = (
        float(seg_t[above90[0]] - seg_t[above10[0]])
        if above10.size and above90.size
        else float("nan")
    )
    band = max(SETTLE_FRACTION, SETTLE_ABS_N / abs(size))
    outside = np.flatnonzero(np.abs(seg - 1.0) > band)
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] == seg.size - 1:
        settle = float("nan")
    else:
        settle = float(seg_t[outside[-1] + 1])
    return StepMetrics(float(t[k0]), float(size), overshoot, rise, settle)


def run_metrics(
    t: FloatArray, reference: FloatArray, measured: FloatArray, command: FloatArray
) -> RunMetrics:
    """All metrics of one run sampled at times ``t`` (s)."""
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    e = reference - measured
    ks = step_changes(reference)
    bounds = [*ks.tolist(), t.size]
    steps = tuple(
        _step_metrics(t, reference, measured, a, b) for a, b in itertools.pairwise(bounds)
    )
    since = np.zeros_like(t)
    start = 0
    for k in [*ks.tolist(), t.size]:
        since[start:k] = t[start:k] - t[start]
        start = k
    du = np.diff(command)
    moving = du[np.abs(du) > CHATTER_DEADBAND_MM]
    flips = int(np.sum(np.sign(moving[1:]) != np.sign(moving[:-1]))) if moving.size > 1 else 0
    duration = float(t[-1] - t[0]) if t.size > 1 else 1.0
    settled = [s.settling_time_s for s in steps if np.isfinite(s.settling_time_s)]
    return RunMetrics(
        steps=steps,
        iae=float(np.sum(np.abs(e)) * dt),
        ise=float(np.sum(e**2) * dt),
        itae=float(np.sum(since * np.abs(e)) * dt),
        control_effort=float(np.sum(command**2) * dt),
        total_variation=float(np.sum(np.abs(du))),
        chattering_per_s=flips / duration,
        overshoot_pct=float(np.mean([s.overshoot_pct for s in steps])) if steps else 0.0,
        settling_time_s=float(np.mean(settled)) if settled else float("nan"),
        tracking_rms_n=float(np.sqrt(np.mean(e**2))),
    )


def mean_sd(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (NaNs ignored)."""
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return float("nan"), float("nan")
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0
