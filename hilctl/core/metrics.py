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


# ------------------------------------------------------------------ the reference's jumps
#: A move of the reference of at least this much (N), in one direction, is a jump.
JUMP_MIN_N = 0.5
#: What the reference may change per sample (N) and still count as standing.
JUMP_STILL_N = 1e-3
#: How long after a jump its overshoot and settling are looked for (s), at most.
JUMP_WINDOW_S = 0.3
#: The force's low-pass for the jump figures: 2nd-order Butterworth, zero phase, at this
#: frequency (Hz). The drive's own bandwidth is 1/(2π·20 ms) ≈ 8 Hz, so a real overshoot
#: passes; the load cell's noise is white to 500 Hz, and a single-sample peak of it over
#: thousands of samples is no overshoot.
FORCE_FILTER_HZ = 20.0


@dataclass(frozen=True)
class JumpFigures:
    jumps: int
    overshoot_pct: float  # the mean over jumps, on the filtered force
    overshoot_raw_pct: float  # the same on the raw force
    settling_ms: float  # the mean over jumps that settled
    iae_n_s: float  # ∫|F_ref − F| dt over the run, raw


def reference_jumps(reference: FloatArray, min_n: float = JUMP_MIN_N) -> list[tuple[int, int]]:
    """(start, end) sample of each move of the reference by at least ``min_n`` in one
    direction (a step, or a ramp at the slew limit), end being where it stops or turns."""
    d = np.diff(reference)
    sign = np.where(d > JUMP_STILL_N, 1, np.where(d < -JUMP_STILL_N, -1, 0))
    out = []
    k = 0
    while k < sign.size:
        if sign[k] == 0:
            k += 1
            continue
        start = k
        while k < sign.size and sign[k] == sign[start]:
            k += 1
        if abs(reference[k] - reference[start]) >= min_n:
            out.append((start, k))
    return out


def jump_figures(t: FloatArray, reference: FloatArray, measured: FloatArray) -> JumpFigures:
    """Overshoot, settling and IAE at the reference's jumps (:func:`reference_jumps`). The
    overshoot is how far the force runs past the reference after the jump, in its direction,
    in % of the jump; settling is the time from the jump's end until the force stays within
    the larger of 2 % of the jump and 0.05 N of the reference (in the window)."""
    from scipy.signal import butter, filtfilt  # lazy: only the figures need it

    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    ok = np.isfinite(reference) & np.isfinite(measured)
    r, y = reference[ok], measured[ok]
    iae = float(np.sum(np.abs(r - y)) * dt)
    nan = float("nan")
    if r.size < 16 or dt <= 0:
        return JumpFigures(0, nan, nan, nan, iae)
    cutoff = FORCE_FILTER_HZ * 2.0 * dt  # of the Nyquist frequency
    # Sampled at 40 Hz or slower there is nothing above the cut-off to take away.
    yf = filtfilt(*butter(2, cutoff), y) if cutoff < 1.0 else y
    jumps = reference_jumps(r)
    window = max(1, round(JUMP_WINDOW_S / dt))
    over, raw, settle = [], [], []
    for i, (k0, k1) in enumerate(jumps):
        size = r[k1] - r[k0]
        end = min(k1 + window, jumps[i + 1][0] if i + 1 < len(jumps) else r.size)
        if end <= k1:
            continue
        past = np.sign(size) * (yf[k1:end] - r[k1:end])
        past_raw = np.sign(size) * (y[k1:end] - r[k1:end])
        over.append(max(0.0, float(past.max())) / abs(size) * 100.0)
        raw.append(max(0.0, float(past_raw.max())) / abs(size) * 100.0)
        band = max(SETTLE_FRACTION * abs(size), SETTLE_ABS_N)
        outside = np.flatnonzero(np.abs(yf[k1:end] - r[k1:end]) > band)
        if outside.size == 0:
            settle.append(0.0)
        elif outside[-1] < end - k1 - 1:
            settle.append(float(outside[-1] + 1) * dt * 1000.0)
    return JumpFigures(
        len(over),
        float(np.mean(over)) if over else nan,
        float(np.mean(raw)) if raw else nan,
        float(np.mean(settle)) if settle else nan,
        iae,
    )
