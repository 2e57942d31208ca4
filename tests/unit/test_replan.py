"""The replan's optimiser (hilctl/core/replan.py), tier (a): against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from hilctl.core.parts import whole
from hilctl.core.replan import (
    GoalWeights,
    Objective,
    goals,
    least_squares_system,
    segment_edges,
    segment_forces,
)


def test_segment_edges() -> None:
    assert segment_edges(0.0, 60.0, 5.0) == [0.0, *range(5, 60, 5), 60.0]
    assert segment_edges(52.6, 60.0, 5.0) == [52.6, 60.0]  # a first piece < half joins
    assert segment_edges(51.0, 60.0, 5.0) == [51.0, 55.0, 60.0]
    assert segment_edges(58.0, 60.0, 10.0) == [58.0, 60.0]


def test_the_goals_weight_the_final_tip_and_the_seeds_ahead() -> None:
    at, w, tau = goals(40.0, 80.0, [16.0, 48.0, 64.0, 80.0], 1.0, GoalWeights(), 0.2, 0.0)
    assert at.tolist() == [48.0, 64.0, 80.0]  # the seed at 16 mm is behind
    assert w.tolist() == [1.0, 1.0, 10.0] and tau.tolist() == [0.2, 0.2, 0.2]
    _, w, _ = goals(40.0, 80.0, [48.0], 1.0, GoalWeights(final_tip=4.0, seed=9.0), 0.0, 0.0)
    assert w.tolist() == [3.0, 2.0]


def test_the_path_term_is_the_trapezoid_rule_of_the_remaining_path() -> None:
    """Σ_g w_g² over the path's points is path_per_mm × the remaining length; the points
    aim at the desired line τ, the seeds and the final depth at the seeds' target."""
    weights = GoalWeights(final_tip=0.0, seed=0.0, path_per_mm=2.0)
    at, w, tau = goals(70.0, 80.0, [75.0, 80.0], 1.0, weights, 0.5, -1.0)
    assert at.tolist() == pytest.approx(list(np.arange(71.0, 81.0)))
    assert float(np.sum(w**2)) == pytest.approx(
        2.0 * (10.0 - 0.5)
    )  # z = d (weight ½) is not a goal
    assert w[-1] ** 2 == pytest.approx(2.0 * 0.5)  # the end of the trapezoid
    assert tau[at.tolist().index(75.0)] == 0.5 and tau[0] == -1.0 and tau[-1] == 0.5
    # With a seed weight the seed's row carries both terms.
    at, w, _ = goals(70.0, 80.0, [75.0], 1.0, GoalWeights(100.0, 1.0, 2.0), 0.0, 0.0)
    assert w[at.tolist().index(75.0)] ** 2 == pytest.approx(1.0 + 2.0)
    assert w[-1] ** 2 == pytest.approx(100.0 + 1.0)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    goals=st.integers(1, 6),
    segments=st.integers(1, 8),
    lam2=st.floats(1e-4, 1e-1),
    mu2=st.floats(0.0, 1e-1),
    force_now=st.floats(-4.0, 4.0),
)
def test_unbounded_it_is_the_normal_equations_solution(
    seed: int, goals: int, segments: int, lam2: float, mu2: float, force_now: float
) -> None:
    """With bounds that do not bind, the forces are the closed form of the regularised
    least squares, (SᵀW²S + λ²I + μ²DᵀD) F = Sᵀ W² (τ − base) + μ² F_now e₀, written out
    term by term (not from least_squares_system)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(0.0, 1.0, goals)
    slopes = rng.normal(0.0, 0.3, (goals, segments))
    w = rng.uniform(0.5, 10.0, goals)
    target = 0.1
    d = np.eye(segments) - np.eye(segments, k=-1)  # row 0: F_0 (against F_now), then steps
    e0 = np.zeros(segments)
    e0[0] = 1.0
    lhs = slopes.T @ np.diag(w**2) @ slopes + lam2 * np.eye(segments) + mu2 * d.T @ d
    rhs = slopes.T @ (w**2 * (target - base)) + mu2 * force_now * e0
    closed = np.linalg.solve(lhs, rhs)
    objective = Objective(w, target, lam2, mu2, force_now)
    got = whole(segment_forces(base, slopes, objective, limit_n=1e9))
    np.testing.assert_allclose(got, closed, rtol=1e-6, atol=1e-8)


def test_a_binding_bound_clips_a_single_segment() -> None:
    """One segment, one goal: the optimum is a scalar; bounded, it is that scalar clipped."""
    base, slope = np.array([2.0]), np.array([[0.5]])
    objective = Objective(np.ones(1), 0.0, 1e-6, 0.0, 0.0)
    free = whole(segment_forces(base, slope, objective, limit_n=100.0))
    assert free[0] == pytest.approx(-2.0 / 0.5, rel=1e-4)
    clipped = whole(segment_forces(base, slope, objective, limit_n=3.0))
    assert clipped[0] == pytest.approx(-3.0)


def test_the_system_has_a_row_per_term() -> None:
    objective = Objective(np.ones(3), 0.0, 1.0, 1.0, 2.0)
    a, b = least_squares_system(np.zeros(3), np.ones((3, 4)), objective)
    assert a.shape == (3 + 4 + 4, 4) and b.shape == (11,)
    assert b[3 + 4] == pytest.approx(2.0)  # μ F_now, against the first segment


def test_non_finite_model_runs_are_refused() -> None:
    with pytest.raises(ValueError, match="not finite"):
        objective = Objective(np.ones(1), 0.0, 1.0, 1.0, 0.0)
        whole(segment_forces(np.array([np.nan]), np.ones((1, 1)), objective, 4.0))


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    goals=st.integers(1, 6),
    segments=st.integers(1, 12),
    limit=st.floats(0.05, 20.0),
    force_now=st.floats(-3.0, 3.0),
)
def test_the_forces_are_lsq_linears_bit_for_bit_in_one_part_or_two(
    seed: int, goals: int, segments: int, limit: float, force_now: float
) -> None:
    """The unconstrained solve first, BVLS only if a bound binds: the same array as one
    call of scipy's lsq_linear (BVLS) on the same system, bit for bit, and one yield
    exactly when a bound binds (its own real-time cycle)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(0.0, 1.0, goals)
    slopes = rng.normal(0.0, 0.3, (goals, segments))
    objective = Objective(rng.uniform(0.5, 10.0, goals), 0.1, 0.01, 0.1, force_now)
    a, b = least_squares_system(base, slopes, objective)
    ref = lsq_linear(a, b, bounds=(-limit, limit), method="bvls")
    parts = segment_forces(base, slopes, objective, limit)
    yields = 0
    while True:
        try:
            next(parts)
            yields += 1
        except StopIteration as done:
            got = done.value
            break
    assert got.tobytes() == np.asarray(ref.x).tobytes()
    # lsq_linear's status 3: "the unconstrained solution is optimal"
    assert yields == (0 if ref.status == 3 else 1)
