"""Preoperative planning (Eq 16–17, spec §2).

The corrective force is a step profile F_lc on [d_l1, d_l2] with d_l2 fixed (60 mm by
default). The cost is the integral over the inserted part of the squared distance between the
needle at the final depth and the desired straight segment τ,

    R(F_lc, d_l1) = ∫_{l0}^{l0+d_f} (u(d_f, z) − τ(z))² dz   [mm³],

which, unlike the paper's sum over points, does not depend on their spacing. It is minimised
over |F_lc| ≤ F_max, 0 ≤ d_l1 ≤ d_l2 by a pattern search (Hooke–Jeeves with step halving,
started from the best points of a coarse lattice; scipy has none built in).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hilctl.core.needle import FloatArray, ForceProfile, Insertion, RitzModel, insert

#: Gauss–Legendre panels × points for the cost integral over the inserted part.
_COST_PANELS = 32
_COST_X, _COST_W = np.polynomial.legendre.leggauss(4)


@dataclass(frozen=True)
class Plan:
    """The preoperative plan and the planned tip trajectory (the intraoperative reference)."""

    force_n: float
    start_depth_mm: float
    stop_depth_mm: float
    cost_mm3: float
    depth_mm: FloatArray
    tip_deflection_mm: FloatArray
    evaluations: int

    def as_dict(self) -> dict[str, object]:
        """The plan as ``hilctl plan --json`` gives it (spec §7's keys)."""
        return {
            "force_n": self.force_n,
            "start_depth_mm": self.start_depth_mm,
            "stop_depth_mm": self.stop_depth_mm,
            "cost_mm3": self.cost_mm3,
            "depth_mm": self.depth_mm.tolist(),
            "tip_deflection_mm": self.tip_deflection_mm.tolist(),
            "evaluations": self.evaluations,
        }

    @property
    def profile(self) -> ForceProfile:
        return ForceProfile(self.force_n, self.start_depth_mm, self.stop_depth_mm)

    def __post_init__(self) -> None:
        # The trajectory with its start at the tissue surface, once (tip_at runs at 1 kHz).
        d = np.concatenate([[0.0], self.depth_mm])
        u = np.concatenate([[0.0], self.tip_deflection_mm])
        object.__setattr__(self, "_d", d.tolist())
        object.__setattr__(self, "_u", u.tolist())
        with np.errstate(divide="ignore", invalid="ignore"):  # a repeated depth: never used
            object.__setattr__(self, "_slope", (np.diff(u) / np.diff(d)).tolist())

    def tip_at(self, depth_mm: float) -> float:
        """The planned tip deflection at ``depth_mm`` (0 at the tissue surface): ``np.interp``
        on the planned path, the same float for float (tested), without its per-call cost."""
        d, u = self._d, self._u  # type: ignore[attr-defined]
        if not depth_mm > d[0]:
            return u[0] if depth_mm == depth_mm else math.nan
        if depth_mm >= d[-1]:
            return u[-1]
        j = bisect.bisect_right(d, depth_mm) - 1
        return self._slope[j] * (depth_mm - d[j]) + u[j]  # type: ignore[attr-defined]


def shape_cost_mm3(model: RitzModel, insertion: Insertion, desired_offset_mm: float = 0.0) -> float:
    """R = ∫ over the inserted part of (u(d_f, z) − τ)² dz at the final depth, in mm³."""
    l0 = model.params.guide_to_tissue_mm
    l = insertion.final_free_length_mm
    edges = np.linspace(l0, l, _COST_PANELS + 1)
    h = np.diff(edges)
    z = (edges[:-1, None] + 0.5 * h[:, None] * (_COST_X[None, :] + 1.0)).ravel()
    w = (0.5 * h[:, None] * _COST_W[None, :]).ravel()
    u = model.deflection(insertion.final_g, l, z)
    return float(np.sum(w * (u - desired_offset_mm) ** 2))


def pattern_search(
    f: Callable[[FloatArray], float],
    lower: FloatArray,
    upper: FloatArray,
    lattice: int = 9,
    starts: int = 3,
    tol: float = 1e-3,
    max_evals: int = 2000,
) -> tuple[FloatArray, float, int]:
    """Hooke–Jeeves pattern search in the box [lower, upper]; returns (x, f(x), evaluations).

    Coordinates are scaled to the unit box so that one step size serves every variable.
    *Search step*: a ``lattice``-point-per-axis grid over the box; Hooke–Jeeves starts from
    its ``starts`` best points and the best result is kept (the planning cost can have a
    second valley for the other sign of the force). *Exploration*: ±step along each axis,
    keeping what improves. *Pattern move*: after a successful exploration, jump on by the
    displacement just made and explore there, which accelerates along a long diagonal
    valley such as the planning cost's (a larger force applied later does about the same).
    When exploration fails the step is halved; a start ends when its step is below ``tol``
    (of the box), the whole search after ``max_evals`` evaluations.
    """
    span = upper - lower
    cache: dict[tuple[float, ...], float] = {}

    def fu(y: FloatArray) -> float:
        y = np.clip(y, 0.0, 1.0)
        key = tuple(np.round(y, 12))
        if key not in cache:
            cache[key] = f(lower + y * span)
        return cache[key]

    dim = lower.size
    axes_1d = [np.linspace(0.0, 1.0, lattice)] * dim
    grid = np.stack(np.meshgrid(*axes_1d, indexing="ij"), -1).reshape(-1, dim)
    values = np.array([fu(y) for y in grid])
    best_y, best_f = grid[0], math.inf
    for start in np.argsort(values)[:starts]:
        y, fy = _hooke_jeeves(
            fu, grid[start], 0.5 / (lattice - 1), tol, lambda: len(cache) >= max_evals
        )
        if fy < best_f:
            best_y, best_f = y, fy
    return lower + best_y * span, best_f, len(cache)


def _explore(
    fu: Callable[[FloatArray], float], y: FloatArray, fy: float, step: float
) -> tuple[FloatArray, float]:
    y = y.copy()
    for i in range(y.size):
        for sgn in (1.0, -1.0):
            trial = y.copy()
            trial[i] = min(max(trial[i] + sgn * step, 0.0), 1.0)
            if trial[i] == y[i]:
                continue
            ft = fu(trial)
            if ft < fy:
                y, fy = trial, ft
                break
    return y, fy


def _hooke_jeeves(
    fu: Callable[[FloatArray], float],
    base: FloatArray,
    step: float,
    tol: float,
    exhausted: Callable[[], bool],
) -> tuple[FloatArray, float]:
    """Hooke–Jeeves from ``base`` in unit-box coordinates."""
    f_base = fu(base)
    while step >= tol and not exhausted():
        y, fy = _explore(fu, base, f_base, step)
        if fy >= f_base:
            step *= 0.5
            continue
        while not exhausted():  # pattern moves while they pay
            jump = np.clip(y + (y - base), 0.0, 1.0)
            base, f_base = y, fy
            y, fy = _explore(fu, jump, fu(jump), step)
            if fy >= f_base:
                break
    return np.clip(base, 0.0, 1.0), f_base


def make_plan(
    model: RitzModel,
    depth_mm: float,
    step_mm: float,
    max_force_n: float = 4.0,
    stop_depth_mm: float = 60.0,
    desired_offset_mm: float = 0.0,
) -> Plan:
    """Minimise R over (F_lc, d_l1) and return the plan with its tip trajectory."""

    def cost(x: FloatArray) -> float:
        profile = ForceProfile(float(x[0]), float(x[1]), stop_depth_mm)
        return shape_cost_mm3(model, insert(model, depth_mm, step_mm, profile), desired_offset_mm)

    lower = np.array([-max_force_n, 0.0])
    upper = np.array([max_force_n, stop_depth_mm])
    x, fx, evals = pattern_search(cost, lower, upper)
    profile = ForceProfile(float(x[0]), float(x[1]), stop_depth_mm)
    ins = insert(model, depth_mm, step_mm, profile)
    return Plan(
        profile.force_n,
        profile.start_depth_mm,
        stop_depth_mm,
        fx,
        ins.depth_mm,
        ins.tip_deflection_mm,
        evals,
    )
