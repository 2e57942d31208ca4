"""The replan's optimiser (spec §8: replan the rest of the path from the measured state):
pure numerics, no model runs and no I/O.

The loop (:mod:`hilctl.control.loop`) runs the model once without force and once per force segment
from the measured state; the tip at the goals (the remaining seeds and the final depth) is
affine in the segment forces F::

    tip(F) = base + S F        (base: no force; S[:, j]: the tip per newton on segment j)

and :func:`segment_forces` picks F, within ±limit, minimising

    Σ_g w_g² (tip_g(F) − τ_g)²  +  λ² ‖F‖²  +  μ² (Σ_j (F_j − F_{j−1})² + (F_0 − F_now)²)

with w_g² = ``final_tip_weight`` at the final depth, ``seed_weight`` at a seed, plus
``path_weight_per_mm``·Δz at the points of the remaining path (the paper's R = ∫(u − τ)² dz
by the trapezoid rule; off by default): a small bounded linear least squares
(``scipy.optimize.lsq_linear``, BVLS). τ_g is the seeds' lateral target at a seed and the
final depth, the desired line elsewhere. λ keeps the forces finite where the final tip
hardly answers a force before d_l2 (late in the insertion); μ smooths the steps between
segments and from the force applied now.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import lsq_linear

FloatArray = NDArray[np.float64]


def segment_edges(depth_mm: float, stop_mm: float, segment_mm: float) -> list[float]:
    """From ``depth_mm`` to d_l2 at the multiples of ``segment_mm``; a first piece shorter
    than half a segment joins the next, so that the force applied now has room."""
    inner = np.arange(segment_mm, stop_mm, segment_mm)
    inner = inner[inner > depth_mm + 0.5 * segment_mm]
    return [depth_mm, *(float(x) for x in inner), stop_mm]


@dataclass(frozen=True)
class GoalWeights:
    """What the replan's tip errors weigh (``[loop]``): w² of the final tip, of each seed, and
    of the path per mm."""

    final_tip: float = 100.0
    seed: float = 1.0
    path_per_mm: float = 0.0


def goals(
    depth_mm: float,
    final_mm: float,
    seeds_mm: list[float],
    step_mm: float,
    weights: GoalWeights,
    seed_target_mm: float,
    path_target_mm: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(goal depths, w_g, τ_g) for a replan from ``depth_mm``: the seeds still ahead, the
    final depth, and (with a path weight) the remaining path every ``step_mm``."""
    ahead = {s for s in seeds_mm if s > depth_mm}
    path: dict[float, float] = {}  # depth → w² (the trapezoid rule; z = d is measured)
    if weights.path_per_mm > 0 and final_mm > depth_mm:
        n = max(1, math.ceil((final_mm - depth_mm) / step_mm - 1e-9))
        dz = (final_mm - depth_mm) / n
        for i in range(1, n + 1):
            z = final_mm if i == n else float(depth_mm + (final_mm - depth_mm) * i / n)
            path[z] = weights.path_per_mm * dz * (0.5 if i == n else 1.0)
    at = np.asarray(sorted(ahead | {final_mm} | set(path)))
    is_final = at >= final_mm - 1e-9
    is_seed = np.isin(at, list(ahead))
    w2 = np.where(is_final, weights.final_tip, np.where(is_seed, weights.seed, 0.0))
    w2 = w2 + np.asarray([path.get(float(z), 0.0) for z in at])
    target = np.where(is_final | is_seed, seed_target_mm, path_target_mm)
    return at, np.sqrt(w2), target


@dataclass(frozen=True)
class Objective:
    """The terms of the objective above: w_g and τ_g per goal (τ may be one value for
    every goal), λ², μ² and F_now."""

    weights: FloatArray
    target_mm: float | FloatArray
    regularization_mm2_per_n2: float
    smoothing_mm2_per_n2: float
    force_now_n: float


def least_squares_system(
    base_mm: FloatArray, slopes_mm_per_n: FloatArray, objective: Objective
) -> tuple[FloatArray, FloatArray]:
    """(A, b) of the objective as ‖A F − b‖²: rows for the weighted goals, the Tikhonov
    term, the step from the force now, and the steps between segments."""
    o = objective
    m = slopes_mm_per_n.shape[1]
    lam = math.sqrt(o.regularization_mm2_per_n2)
    mu = math.sqrt(o.smoothing_mm2_per_n2)
    diff = mu * (np.eye(m) - np.eye(m, k=-1))
    a_mat = np.vstack([o.weights[:, None] * slopes_mm_per_n, lam * np.eye(m), diff])
    rhs = np.concatenate(
        [-o.weights * (base_mm - o.target_mm), np.zeros(m), [mu * o.force_now_n], np.zeros(m - 1)]
    )
    return a_mat, rhs


def segment_forces(
    base_mm: FloatArray, slopes_mm_per_n: FloatArray, objective: Objective, limit_n: float
) -> Generator[None, None, FloatArray]:
    """The segment forces (N) minimising the objective within ±``limit_n``: the value of a
    computation in parts (:mod:`hilctl.core.parts`).

    ``base_mm`` (G,) and ``slopes_mm_per_n`` (G, M) from the model runs. Raises ValueError
    for non-finite inputs (the caller removes the force instead).

    First the unconstrained least squares, ``np.linalg.lstsq`` as ``lsq_linear`` calls it:
    within the bounds it is the optimum (the problem is convex), and ``lsq_linear`` would
    return that same array. Only if a bound binds, after a yield, ``lsq_linear``'s BVLS
    (long enough in a real-time cycle to be given a cycle of its own)."""
    if not (np.isfinite(base_mm).all() and np.isfinite(slopes_mm_per_n).all()):
        raise ValueError("model runs are not finite")
    a_mat, rhs = least_squares_system(base_mm, slopes_mm_per_n, objective)
    free = np.linalg.lstsq(a_mat, rhs, rcond=-1)[0]
    if np.all((free >= -limit_n) & (free <= limit_n)):  # scipy's own test (in_bounds)
        return np.asarray(free)
    yield
    return np.asarray(lsq_linear(a_mat, rhs, bounds=(-limit_n, limit_n), method="bvls").x)
