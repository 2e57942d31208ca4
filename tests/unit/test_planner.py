"""The preoperative planner (Eq 16–17)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hilctl.core.needle import ForceProfile, NeedleParams, RitzModel, insert
from hilctl.core.planner import make_plan, shape_cost_mm3


def test_nominal_plan_is_about_3_to_4_newtons_against_the_bevel() -> None:
    model = RitzModel(NeedleParams())
    plan = make_plan(model, 80.0, 0.5)
    assert -4.0 <= plan.force_n <= -2.5  # opposite in sign to F_c = +0.3 N
    assert 0.0 <= plan.start_depth_mm <= 60.0
    assert plan.stop_depth_mm == 60.0
    free = insert(model, 80.0, 0.5, ForceProfile())
    assert abs(plan.tip_deflection_mm[-1]) < 0.2 * free.tip_deflection_mm[-1]


@pytest.mark.parametrize(
    "params",
    [
        NeedleParams(),
        NeedleParams(stiffness_n_per_mm2=0.17),
        NeedleParams(stiffness_n_per_mm2=0.02, cutting_force_n=0.2),
    ],
)
def test_plan_is_no_worse_than_a_fine_grid(params: NeedleParams) -> None:
    model = RitzModel(params)
    step = 1.0  # the same cost for both; a coarser step keeps the grid affordable

    def cost(force: float, start: float) -> float:
        return shape_cost_mm3(model, insert(model, 80.0, step, ForceProfile(force, start, 60.0)))

    plan = make_plan(model, 80.0, step)
    grid = min(cost(f, d) for f in np.linspace(-4.0, 4.0, 41) for d in np.linspace(0, 60, 61))
    assert plan.cost_mm3 <= grid + 1e-12
    assert plan.cost_mm3 == pytest.approx(cost(plan.force_n, plan.start_depth_mm), rel=1e-12)
    assert abs(plan.force_n) <= 4.0 and 0.0 <= plan.start_depth_mm <= 60.0


def test_cost_is_continuous_in_start_depth() -> None:
    """Steps carry the profile's mean force, so R has no jumps as d_l1 crosses a step end."""
    model = RitzModel(NeedleParams())
    d = np.linspace(4.0, 6.0, 81)
    r = np.array(
        [shape_cost_mm3(model, insert(model, 80.0, 0.5, ForceProfile(-4.0, x, 60.0))) for x in d]
    )
    assert np.max(np.abs(np.diff(r))) < 0.05 * r.mean()


def test_desired_offset_moves_the_plan() -> None:
    model = RitzModel(NeedleParams())
    plan = make_plan(model, 80.0, 1.0, desired_offset_mm=-0.5)
    assert plan.tip_deflection_mm[-1] < make_plan(model, 80.0, 1.0).tip_deflection_mm[-1]


_PLAN = make_plan(RitzModel(NeedleParams()), 80.0, 0.5)


@settings(max_examples=500, deadline=None)
@given(depth=st.one_of(st.floats(-5.0, 90.0), st.sampled_from([0.0, 0.5, 80.0, 40.25])))
@example(depth=math.nan)
def test_tip_at_is_np_interp_on_the_planned_path(depth: float) -> None:
    """The loop's per-cycle lookup against np.interp, float for float."""
    d = np.concatenate([[0.0], _PLAN.depth_mm])
    u = np.concatenate([[0.0], _PLAN.tip_deflection_mm])
    expected = float(np.interp(depth, d, u))
    got = _PLAN.tip_at(depth)
    assert got == expected or (math.isnan(got) and math.isnan(expected))
