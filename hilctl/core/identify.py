"""Online estimate of the tissue the needle is in: an effective K and F_c (spec §8).

The controller's model assumes the nominal tissue; the plant may be ±30 % off in K and F_c.
Late in an insertion the final tip is decided by force applied before ~50 mm and by the
bevel's drift after d_l2, both predicted by the model, so a model that is 30 % off misses by
half a millimetre whatever the feedback does. This module fits K and F_c to what the needle
actually did.

The data is windows of the measured insertion: from the measured cut path at depth a, the
model inserts to b = a + W with the measured corrective force of each step and predicts the
tip at each step's end; the measured tips are the cut path there. For a fixed K the
prediction is affine in F_c (the quasi-static insertion is linear in its loads), so two runs
per K give it for every F_c. K enters nonlinearly, so it is taken on a grid of factors of
the nominal K; for each grid K the sums that least squares needs are accumulated over all
windows so far, F_c comes in closed form, and the best K is refined by a parabola through
the cost at its neighbours (in log K). Gaussian priors around the nominal values keep the
estimate there until the data says otherwise (early, and while the force is constant, K is
hardly observable: the force's changes are what show it).

Cost per window: 2 × len(grid) runs of W / step steps (a few hundred µs at the defaults).
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass

import numpy as np

from hilctl.core.needle import CutPath, FloatArray, RitzModel


@dataclass(frozen=True)
class IdentifySettings:
    """How the tissue is estimated (``[identify]`` in the config)."""

    window_mm: float = 2.0
    step_mm: float = 0.5
    stiffness_factors: tuple[float, ...] = (1.0,)
    prior_stiffness_rel: float = 0.3  # s.d. of ln(K / K_nominal)
    prior_cutting_force_n: float = 0.1  # s.d. of F_c − F_c nominal
    tip_noise_mm: float = 0.03  # the fit's per-point error: estimate noise and model error
    start_depth_mm: float = 2.0
    memory_mm: float = 20.0  # older windows count less: e^(−distance / memory)


@dataclass(frozen=True)
class TissueEstimate:
    stiffness_n_per_mm2: float
    cutting_force_n: float
    windows: int


class TissueIdentifier:
    """Accumulates windows of the measured insertion and estimates (K, F_c)."""

    def __init__(
        self,
        model: RitzModel,
        settings: IdentifySettings,
        nominal_stiffness_n_per_mm2: float,
        nominal_cutting_force_n: float,
    ) -> None:
        self.model = model
        self.s = settings
        self.k0 = nominal_stiffness_n_per_mm2
        self.fc0 = nominal_cutting_force_n
        self.stiffness = self.k0 * np.asarray(settings.stiffness_factors, dtype=np.float64)
        self._log_k = np.log(np.asarray(settings.stiffness_factors, dtype=np.float64))
        # Per grid K: Σ e·e, Σ e·t, Σ t·t, with e the measured tip minus the F_c = 0
        # prediction and t the prediction's change per newton of F_c.
        # Per grid K: Σ e·e, Σ e·t, Σ t·t over the windows so far, with e the measured tip
        # minus the prediction without F_c and t the prediction's change per newton of F_c.
        self._sums = np.zeros((self.stiffness.size, 3))
        self.windows = 0
        self._last_end_mm = 0.0
        self.estimate = TissueEstimate(self.k0, self.fc0, 0)

    def add_window(
        self,
        cut: CutPath,
        l0_mm: float,
        depth_mm: FloatArray,
        force_n: FloatArray,
    ) -> Generator[None, None, TissueEstimate]:
        """Add the window that ends at the newest point of the measured cut path ``cut``;
        ``depth_mm`` and ``force_n`` are the cycles so far (depth not decreasing), for the
        mean force of each step. Its value (``yield from``, or :func:`hilctl.core.parts.whole`)
        is the new estimate (the old one if there was no window to add).

        In parts (:mod:`hilctl.core.parts`): it yields after the window's preparation and
        after each model run; the model keeps its own tissue across the yields (each run
        sets the grid's, and the caller's is put back before the next part runs anything
        else of the model)."""
        s = self.s
        z, u = cut.z_mm, cut.u_mm
        b = float(z[-1]) - l0_mm
        n_steps = max(1, round(s.window_mm / s.step_mm))
        # Start on a point of the measured path, so that the run continues it exactly.
        start = int(np.searchsorted(z, l0_mm + b - s.window_mm + 1e-9)) - 1
        if b < s.start_depth_mm or start < 0:
            return self.estimate
        a = float(z[start]) - l0_mm
        if b - a < 0.5 * s.window_mm:
            return self.estimate
        ends = a + (b - a) * np.arange(1, n_steps + 1) / n_steps
        edges = np.searchsorted(depth_mm, np.concatenate(([a], ends)), side="right")
        forces = np.empty(n_steps)
        for i in range(n_steps):
            lo, hi = edges[i], edges[i + 1]
            forces[i] = float(np.mean(force_n[lo:hi])) if hi > lo else float(force_n[lo - 1])
        measured = np.interp(l0_mm + ends, z, u)
        head = cut.truncated(start + 1)
        model = self.model
        saved = model.stiffness_n_per_mm2, model.cutting_force_n
        new = np.empty_like(self._sums)
        yield
        for j, k in enumerate(self.stiffness):
            runs = []
            for fc in (0.0, 1.0):
                try:
                    model.set_tissue(k, fc)
                    runs.append(model.run_steps(head.copy(), ends, forces)[0])
                finally:
                    model.set_tissue(*saved)
                yield
            e = measured - runs[0]
            t = runs[1] - runs[0]
            new[j] = (e @ e, e @ t, t @ t)
        if not np.isfinite(new).all():  # a failed model run: the window is left out
            return self.estimate
        self._sums *= math.exp(-(b - self._last_end_mm) / s.memory_mm)
        self._sums += new
        self._last_end_mm = b
        self.windows += 1
        self.estimate = self._solve()
        return self.estimate

    def _solve(self) -> TissueEstimate:
        s = self.s
        w = 1.0 / s.tip_noise_mm**2
        pf = 1.0 / s.prior_cutting_force_n**2
        ee, et, tt = (self._sums[:, i] * w for i in range(3))
        # Per grid K: the F_c minimising Σ(e − F_c t)²/σ² + (F_c − F_c0)²/s_F², and the cost.
        fc = (et + pf * self.fc0) / (tt + pf)
        cost = ee - 2 * fc * et + fc**2 * tt + pf * (fc - self.fc0) ** 2
        cost = cost + (self._log_k / s.prior_stiffness_rel) ** 2
        j = int(np.argmin(cost))
        log_k, f = float(self._log_k[j]), float(fc[j])
        if 0 < j < cost.size - 1:
            x = self._log_k[j - 1 : j + 2]
            a2, a1, _ = np.polyfit(x, cost[j - 1 : j + 2], 2)
            if a2 > 0:
                log_k = float(np.clip(-a1 / (2 * a2), x[0], x[2]))
                f = float(np.interp(log_k, x, fc[j - 1 : j + 2]))
        return TissueEstimate(self.k0 * math.exp(log_k), f, self.windows)
