"""The best profile for one plant: successive linearisation of the true plant.

A run of the plant (:class:`~.forward.OpenLoop`) with its tangent linearises the final tip
and the seeds' tips in the knot forces; the bounded linear least squares of that
linearisation (``scipy.optimize.lsq_linear``) weighs the final tip's error first, by a
weight :data:`FINAL_FIRST` times the loop's own, then what the loop's replan weighs
besides (the seeds, the size and the steps of the force), so that among profiles that
reach the target the one the loop's objective prefers is taken. The plant itself, not the
linearisation, then says where that profile lands, and the next solve starts from there
with the same slopes (a chord method: each round one plain run); the slopes are taken
again, a tangent run, when a round does not bring the tip closer. Rounds end when the
plant lands within :data:`TOLERANCE_MM` of the prediction. For a linear-elastic tissue
the slopes are exact and the first solve ends it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import lsq_linear

from hilctl.experiments.oracle.forward import Knots, OpenLoop, Trajectory

FloatArray = NDArray[np.float64]

#: The final tip before anything else: its weight over the loop's final-tip weight.
FINAL_FIRST = 100.0
#: Rounds end when the final tip moves less than this between two (mm).
TOLERANCE_MM = 0.01
MAX_ROUNDS = 8


@dataclass(frozen=True)
class Weights:
    """The loop's replan objective (``[loop]``), per knot where it is per segment."""

    final_tip: float
    seed: float
    force: float  # λ² (mm²/N²)
    smoothing: float  # μ² (mm²/N²)


@dataclass
class Solution:
    knots: Knots
    forces: FloatArray
    trajectory: Trajectory  # the plant's own run of ``forces``
    rounds: int
    converged: bool


def best_profile(
    plant: OpenLoop,
    knots: Knots,
    limit_n: float,
    target_mm: float,
    weights: Weights,
    start: Solution | None = None,
) -> Solution:
    """The profile on ``knots`` within ±``limit_n`` that brings the final tip closest to
    ``target_mm`` on this plant (the module's docstring). ``start``: a solution on other
    knots or bounds to begin from (its forces are interpolated onto these knots)."""
    forces = np.zeros(len(knots))
    if start is not None:
        forces = np.clip(start.knots.force_at(knots.depth_mm, start.forces), -limit_n, limit_n)
    slopes = traj = plant.run(knots, forces, tangent=True)
    n_seeds = len(plant.cfg.seeds.depths_mm)
    rounds, converged = 1, False
    while rounds < MAX_ROUNDS:
        new, predicted = _solve(traj, slopes, forces, limit_n, target_mm, weights, n_seeds)
        nxt = plant.run(knots, new)
        rounds += 1
        held = abs(nxt.final_tip_mm - predicted) < TOLERANCE_MM
        if abs(nxt.final_tip_mm - target_mm) <= abs(traj.final_tip_mm - target_mm) or held:
            forces, traj = new, nxt
            if held:
                converged = True
                break
        else:  # the slopes no longer hold: take them again where the profile is
            slopes = traj = plant.run(knots, forces, tangent=True)
            rounds += 1
    return Solution(knots, forces, traj, rounds, converged)


def _solve(
    traj: Trajectory,
    slopes: Trajectory,
    forces: FloatArray,
    limit_n: float,
    target_mm: float,
    weights: Weights,
    n_seeds: int,
) -> tuple[FloatArray, float]:
    """(forces, the final tip they are predicted to give): the bounded least squares about
    ``forces`` (which ``traj`` ran) with the slopes of ``slopes`` (a tangent run)."""
    d_final, d_seeds = slopes.d_final, slopes.d_seeds
    assert d_final is not None and d_seeds is not None
    n = forces.size
    rows: list[FloatArray] = []
    rhs: list[FloatArray] = []
    w = np.sqrt(FINAL_FIRST * weights.final_tip)
    rows.append(w * d_final[None, :])
    rhs.append(np.atleast_1d(w * (target_mm - traj.final_tip_mm + d_final @ forces)))
    if weights.seed and d_seeds.size:
        # Every seed but the last (at the final depth, which the final tip weighs).
        ws = np.sqrt(weights.seed)
        g = d_seeds[: n_seeds - 1]
        tips = traj.seed_tips_mm[: n_seeds - 1]
        rows.append(ws * g)
        rhs.append(ws * (target_mm - tips + g @ forces))
    if weights.force:
        rows.append(np.sqrt(weights.force) * np.eye(n))
        rhs.append(np.zeros(n))
    if weights.smoothing:
        # The steps between knots, from zero at the start and to zero at the stop.
        d = np.eye(n + 1, n) - np.eye(n + 1, n, -1)
        rows.append(np.sqrt(weights.smoothing) * d)
        rhs.append(np.zeros(n + 1))
    a = np.vstack(rows)
    b = np.concatenate([np.ravel(r) for r in rhs])
    res = lsq_linear(a, b, bounds=(-limit_n, limit_n), method="bvls")
    x = np.asarray(res.x)
    return x, float(traj.final_tip_mm + d_final @ (x - forces))
