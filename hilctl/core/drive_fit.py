"""The fit of ``hilctl drive identify``: the drive model hilctl uses, from the setpoints the
excitation sent and the forces the loop saw, cycle by cycle.

The model, per cycle k of period dt (the first-order lag in the explicit form the drive's
firmware and firmware_sim step it in; the loop's own sample of delay is inside D)::

    x_k = a·x_(k−1) + (1 − a)·u(k − D),   a = 1 − dt/τ
    F_k = g·x_k + b

with the setpoint u held between cycles and delayed by a fractional number of cycles D
(linear interpolation), g the static gain of contact and needle in series and b the load
cell's offset. The loop's model (hilctl.control.controllers.nominal_drive_model) counts
the drive's dead time and one cycle of its own, so the drive's dead time is (D − 1)·dt.

D is found over whole cycles first (each with g, τ and b fitted), then refined with the
rest; each parameter's standard deviation is the least-squares one, from the Jacobian at
the optimum and the residuals' variance (white load-cell noise assumed: a coloured
residual makes them optimistic).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.signal import lfilter

#: The whole-cycle delays tried before the refinement.
MAX_DELAY_CYCLES = 40
#: Below this share of the force's variance explained, the drive is not the model's.
MIN_R2 = 0.95
#: A held step's static gain this far off the fitted one (relative) is a drive that
#: saturates.
MAX_GAIN_MISMATCH = 0.2


@dataclass(frozen=True)
class DriveFit:
    """The fitted model (units in the names) with a standard deviation for each."""

    gain_n_per_mm: float
    gain_sd: float
    time_constant_ms: float
    time_constant_sd: float
    delay_cycles: float
    delay_sd: float
    offset_n: float
    offset_sd: float
    r2: float
    residual_rms_n: float
    samples: int


def delayed(u: NDArray[np.float64], d: float) -> NDArray[np.float64]:
    """u delayed by ``d`` ≥ 0 cycles (fractional: linear between neighbours; zeros before
    the start)."""
    m = int(np.floor(d))
    f = d - m
    pad = np.concatenate([np.zeros(m + 1), u])
    n = u.size
    return (1.0 - f) * pad[1 : n + 1] + f * pad[0:n]


def simulate(
    u: NDArray[np.float64], dt_s: float, gain: float, tau_ms: float, d: float, offset: float
) -> NDArray[np.float64]:
    """The model's force for setpoints ``u`` (one per cycle), from rest."""
    a = 1.0 - dt_s / max(tau_ms / 1000.0, dt_s)
    x = lfilter([1.0 - a], [1.0, -a], delayed(u, d))
    return gain * x + offset


def fit_drive(
    u: NDArray[np.float64],
    force: NDArray[np.float64],
    dt_s: float,
    guess: tuple[float, float, float],
) -> DriveFit:
    """Fit the model to setpoints ``u`` and forces ``force`` (one per cycle; NaN where the
    cycle had no force). ``guess``: (gain N/mm, τ ms, offset N) to start from."""
    u = np.asarray(u, dtype=np.float64)
    y = np.asarray(force, dtype=np.float64)
    seen = np.isfinite(y)
    g0, tau0, b0 = guess

    def residual(p: NDArray[np.float64], d: float | None = None) -> NDArray[np.float64]:
        gain, tau, offset = p[:3]
        delay = p[3] if d is None else d
        return (simulate(u, dt_s, gain, tau, delay, offset) - y)[seen]

    lo, hi = [-np.inf, dt_s * 1000.0, -np.inf], [np.inf, 5000.0, np.inf]
    best: tuple[float, NDArray[np.float64], float] | None = None
    for d in range(MAX_DELAY_CYCLES + 1):
        r = least_squares(residual, [g0, tau0, b0], bounds=(lo, hi), args=(float(d),))
        cost = float(r.cost)
        if best is None or cost < best[0]:
            best = (cost, r.x, float(d))
    assert best is not None
    _, p3, d0 = best
    final = least_squares(
        residual,
        [*p3, d0],
        bounds=([*lo, max(0.0, d0 - 1.5)], [*hi, d0 + 1.5]),
        x_scale=[abs(p3[0]) or 1.0, p3[1], 0.01, 1.0],
    )
    res = final.fun
    n, k = res.size, final.x.size
    var = float(res @ res) / max(n - k, 1)
    jac = final.jac
    try:
        cov = np.linalg.inv(jac.T @ jac) * var
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        sd = np.full(k, np.nan)
    ys = y[seen]
    total = float(np.sum((ys - ys.mean()) ** 2))
    gain, tau, offset, delay = (float(v) for v in final.x)
    return DriveFit(
        gain_n_per_mm=gain,
        gain_sd=float(sd[0]),
        time_constant_ms=tau,
        time_constant_sd=float(sd[1]),
        delay_cycles=delay,
        delay_sd=float(sd[3]),
        offset_n=offset,
        offset_sd=float(sd[2]),
        r2=1.0 - float(res @ res) / total if total > 0 else 0.0,
        residual_rms_n=float(np.sqrt(np.mean(res**2))),
        samples=n,
    )


def held_gains(
    u: NDArray[np.float64], force: NDArray[np.float64], offset_n: float, settle: int
) -> list[float]:
    """The static gain (N/mm) of each stretch where the setpoint was held at a non-zero
    level for more than ``settle`` cycles, from its second half."""
    out: list[float] = []
    start = 0
    for k in range(1, u.size + 1):
        if k == u.size or u[k] != u[start]:
            if u[start] != 0.0 and k - start > settle:
                tail = force[start + (k - start) // 2 : k]
                tail = tail[np.isfinite(tail)]
                if tail.size:
                    out.append((float(np.mean(tail)) - offset_n) / float(u[start]))
            start = k
    return out
