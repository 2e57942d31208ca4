"""Tier (a): the Ritz model against closed forms and against the finite-element needle."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from firmware_sim.needle_fe import FENeedle, LayeredTissue
from hilctl.core.needle import (
    CantileverBasis,
    CutPath,
    ForceProfile,
    NeedleParams,
    RitzModel,
    clamped_free_roots,
    depth_grid,
    flexural_rigidity_n_mm2,
    insert,
)

EI = flexural_rigidity_n_mm2(200_000.0, 1.27, 0.84)


def test_flexural_rigidity_of_18g_needle() -> None:
    assert pytest.approx(2.065e4, rel=1e-3) == EI


def test_roots_solve_the_clamped_free_equation() -> None:
    beta = clamped_free_roots(30)
    assert beta[:4] == pytest.approx([1.8751, 4.6941, 7.8548, 10.9955], abs=1e-4)
    assert np.all(np.abs(np.cos(beta) * np.cosh(beta) + 1.0) < 1e-6 * np.cosh(beta))
    assert beta[29] == pytest.approx((2 * 30 - 1) * math.pi / 2, abs=1e-9)


@pytest.mark.parametrize("n_modes", [1, 8, 12, 30])
def test_shape_function_boundary_values(n_modes: int) -> None:
    b = CantileverBasis(n_modes)
    assert b.values(np.array([1.0]))[0] == pytest.approx(np.ones(n_modes), abs=1e-12)
    assert b.values(np.array([0.0]))[0] == pytest.approx(np.zeros(n_modes), abs=1e-12)
    assert b.values(np.array([0.0]), 1)[0] == pytest.approx(np.zeros(n_modes), abs=1e-9)
    # Free end: zero moment and shear (natural boundary conditions of the eigenmodes).
    beta = b.beta
    assert b.values(np.array([1.0]), 2)[0] / beta**2 == pytest.approx(0.0, abs=1e-9)
    assert b.values(np.array([1.0]), 3)[0] / beta**3 == pytest.approx(0.0, abs=1e-9)


def test_stable_form_matches_textbook_form_where_that_still_works() -> None:
    """Eq 8–10 evaluated literally agrees with the stable form for the first modes."""
    b = CantileverBasis(6)
    x = np.linspace(0.0, 1.0, 41)
    for i, beta in enumerate(b.beta):
        gamma = (math.sin(beta) + math.sinh(beta)) / (math.cos(beta) + math.cosh(beta))

        def bracket(t: np.ndarray, be: float = beta, ga: float = gamma) -> np.ndarray:
            return np.sin(be * t) - np.sinh(be * t) - ga * (np.cos(be * t) - np.cosh(be * t))

        k = bracket(np.array(1.0))
        # The textbook form cancels sinh against cosh: ~7 digits lost by mode 6 (e^17).
        assert b.values(x)[:, i] == pytest.approx(bracket(x) / k, abs=1e-7)


@pytest.mark.parametrize("n_modes", [8, 16])
def test_bending_block_closed_form_against_quadrature(n_modes: int) -> None:
    """EI ∫₀ˡ qᵢ'' qⱼ'' dz = δᵢⱼ EI βᵢ⁴ / (4 l³), checked by 400-point Gauss–Legendre."""
    b = CantileverBasis(n_modes)
    l = 97.0
    xg, wg = np.polynomial.legendre.leggauss(400)
    x = 0.5 * (xg + 1.0)
    w = 0.5 * wg
    qdd = b.values(x, 2) / l**2  # d²q/dz²
    numeric = EI * (qdd * (w * l)[:, None]).T @ qdd
    closed = np.diag(b.bending_diagonal(EI, l))
    scale = np.sqrt(np.outer(np.diag(closed), np.diag(closed)))
    assert np.max(np.abs(numeric - closed) / scale) < 1e-9


def test_tabulated_kernel_matches_exact_basis() -> None:
    """The per-cycle kernel (tables, by-parts Ω) equals Φ, Ω by brute-force quadrature."""
    params = NeedleParams(n_modes=12)
    model = RitzModel(params)
    K = params.stiffness_n_per_mm2
    cut = CutPath(40.0)
    for z in np.arange(40.5, 90.01, 0.5):
        cut.append(float(z), 0.02 * (z - 40.0) + 0.3 * math.sin(z / 7.0))
    l = 92.3
    system = model.system(l, cut)
    z_prev, u_prev = cut.last
    xg, wg = np.polynomial.legendre.leggauss(12)
    zs, us = cut.z_mm, cut.u_mm

    def rule(a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
        return a + (b - a) * 0.5 * (xg + 1), (b - a) * 0.5 * wg

    # Φ: the whole tissue span; Ω: segment by segment (u_t linear on each), plus the newest
    # increment, where u_t = (1 − s) u_prev + s·tip and the s-part is the coupling.
    edges = np.linspace(40.0, l, 41)
    zt, wt = (
        np.concatenate(v)
        for v in zip(*(rule(a, b) for a, b in itertools.pairwise(edges)), strict=True)
    )
    qt = model.basis.values(zt / l)
    phi = K * (qt * wt[:, None]).T @ qt
    phi += np.diag(model.basis.bending_diagonal(params.flexural_rigidity_n_mm2, l))
    omega = np.zeros(12)
    for a, b in itertools.pairwise(zs):
        z, w = rule(a, b)
        omega += K * (model.basis.values(z / l) * w[:, None]).T @ np.interp(z, zs, us)
    z, w = rule(z_prev, l)
    s = (z - z_prev) / (l - z_prev)
    qn = model.basis.values(z / l) * (K * w)[:, None]
    omega += qn.T @ ((1 - s) * u_prev)
    couple = qn.T @ s
    assert system.phi == pytest.approx(phi, rel=1e-9, abs=1e-10)  # cumulative-sum round-off
    assert system.omega == pytest.approx(omega, rel=1e-8, abs=1e-10)
    assert system.couple == pytest.approx(couple, rel=1e-8, abs=1e-12)
    assert system.q_c2 == pytest.approx(model.basis.values(np.array([20.0 / l]))[0], abs=1e-10)


def test_antiderivatives_in_closed_form() -> None:
    b = CantileverBasis(10)
    x = np.linspace(0.0, 1.0, 7)
    xg, wg = np.polynomial.legendre.leggauss(60)
    for xe in x[1:]:
        t = 0.5 * xe * (xg + 1)
        w = 0.5 * xe * wg
        assert b.antiderivative(np.array([xe]), 1)[0] == pytest.approx(w @ b.values(t), abs=1e-12)
        assert b.antiderivative(np.array([xe]), 2)[0] == pytest.approx(
            w @ b.antiderivative(t, 1), abs=1e-12
        )


def test_insertion_impulse_response_is_smooth() -> None:
    """The final tip per unit force applied during one step varies smoothly with the step
    (no quadrature noise): its successive differences are monotone."""
    model = RitzModel(NeedleParams(stiffness_n_per_mm2=0.17, cutting_force_n=0.0))
    g = [
        insert(model, 80.0, 0.5, ForceProfile(1.0, 0.5 * k, 0.5 * (k + 1))).tip_deflection_mm[-1]
        for k in range(16)
    ]
    d = np.diff(g)
    assert np.all(d < 0) and np.all(np.diff(d) > 0)


def _no_tissue_system(l: float, n_modes: int = 8) -> tuple[RitzModel, object]:
    model = RitzModel(NeedleParams(stiffness_n_per_mm2=0.0, n_modes=n_modes))
    return model, model.system(l, CutPath(40.0))


def test_tip_force_without_tissue_is_the_cantilever_closed_form() -> None:
    """u(l) = F l³ / (3EI). The exact cubic is not in the span of finitely many eigenmodes:
    the Ritz tip converges from below, 8e-5 low at n = 8 and 1.5e-6 at n = 30."""
    l, force = 100.0, 0.7
    exact = force * l**3 / (3 * EI)
    for n, rel in ((8, 1e-4), (30, 2e-6)):
        model, system = _no_tissue_system(l, n)
        g = model.solve_forward(system, 0.0, cutting_force_n=force)  # type: ignore[arg-type]
        assert 0.0 < exact - g.sum() < rel * exact


def test_force_at_c2_without_tissue_is_the_cantilever_closed_form() -> None:
    """u(l) = F c² (3l − c) / (6 EI) for a point load at c; converges with n."""
    l, c, force = 100.0, 20.0, 2.0
    exact = force * c**2 * (3 * l - c) / (6 * EI)
    errors = []
    for n in (4, 8, 16, 30):
        model, system = _no_tissue_system(l, n)
        g = model.solve_forward(system, force, cutting_force_n=0.0)  # type: ignore[arg-type]
        errors.append(abs(g.sum() - exact) / exact)
    assert errors[-1] < 1e-4
    assert all(b <= a * 1.0000001 for a, b in itertools.pairwise(errors))


def test_reverse_model_round_trip() -> None:
    """The reverse model returns the force the forward model needs to hit δ_e (1e-9)."""
    model = RitzModel(NeedleParams())
    ins = insert(model, 55.0, 0.5, ForceProfile(-2.0, 10.0, 60.0))
    for force in (-3.7, -1.0, 0.0, 2.5):
        system = model.system(40.0 + 55.5, ins.cut_path)
        tip = float(model.solve_forward(system, force).sum())
        f_back, g = model.solve_reverse(system, tip)
        assert f_back == pytest.approx(force, rel=1e-9, abs=1e-9)
        assert g.sum() == pytest.approx(tip, rel=1e-12, abs=1e-12)
    for target in (-0.4, 0.0, 0.9):
        f_star, _ = model.solve_reverse(system, target)
        assert model.solve_forward(system, f_star).sum() == pytest.approx(target, abs=1e-10)


def test_compliance_grows_monotonically_with_modes() -> None:
    """A fixed load on nested Ritz spaces: the compliance F·u(l) is non-decreasing in n."""
    tips = []
    for n in range(1, 21):
        model = RitzModel(NeedleParams(n_modes=n))
        cut = CutPath(40.0)
        cut.append(119.0, 0.0)  # a straight, already cut path: no history effect
        system = model.system(120.0, cut)
        tips.append(float(model.solve_forward(system, 0.0).sum()))
    assert all(b >= a - 1e-12 for a, b in itertools.pairwise(tips))


def test_insertion_converges_in_modes() -> None:
    """With the cut-path history the tip is not monotone in n (the path itself changes with
    n); the error against n = 30 still shrinks from n = 4 on and is < 0.3 % at n = 8."""
    profile = ForceProfile(-3.0, 10.0, 60.0)
    ref = insert(RitzModel(NeedleParams(n_modes=30)), 80.0, 0.5, profile).tip_deflection_mm[-1]
    err = [
        abs(
            insert(RitzModel(NeedleParams(n_modes=n)), 80.0, 0.5, profile).tip_deflection_mm[-1]
            - ref
        )
        for n in (4, 8, 12, 20)
    ]
    assert all(b < a for a, b in itertools.pairwise(err))
    assert err[1] / abs(ref) < 3e-3


def test_nominal_uncorrected_deflection_is_about_3_5_mm() -> None:
    ins = insert(RitzModel(NeedleParams()), 80.0, 0.5, ForceProfile())
    assert 3.3 < ins.tip_deflection_mm[-1] < 3.8


def _fe_insertion(
    params: NeedleParams, profile: ForceProfile, depth: float = 80.0, step: float = 0.5
) -> np.ndarray:
    fe = FENeedle(
        params.flexural_rigidity_n_mm2,
        params.guide_to_tissue_mm,
        params.guide_to_force_mm,
        LayeredTissue.homogeneous(params.guide_to_tissue_mm, params.stiffness_n_per_mm2),
    )
    tips, prev = [], 0.0
    for d in depth_grid(depth, step):
        tips.append(
            fe.step(
                params.guide_to_tissue_mm + d, profile.mean_over(prev, d), params.cutting_force_n
            )
        )
        prev = d
    assert fe.n_elements >= 100
    return np.array(tips)


@pytest.mark.parametrize(
    ("params", "profile"),
    [
        (NeedleParams(), ForceProfile(0.0, 0.0, 60.0)),
        (NeedleParams(), ForceProfile(-3.0, 10.0, 60.0)),
        (
            NeedleParams(stiffness_n_per_mm2=0.17, cutting_force_n=0.5),
            ForceProfile(-2.0, 20.0, 60.0),
        ),
        (
            NeedleParams(stiffness_n_per_mm2=0.02, guide_to_tissue_mm=30.0, guide_to_force_mm=12.0),
            ForceProfile(1.5, 5.0, 40.0),
        ),
    ],
)
def test_ritz_agrees_with_finite_elements(params: NeedleParams, profile: ForceProfile) -> None:
    """Model validation (spec §3): Ritz n = 8 within 2 % of the FE tip over a full insertion."""
    ritz = insert(RitzModel(params), 80.0, 0.5, profile).tip_deflection_mm
    fe = _fe_insertion(params, profile)
    assert np.max(np.abs(ritz - fe)) <= 0.02 * np.max(np.abs(fe))
    assert abs(ritz[-1] - fe[-1]) <= 0.02 * abs(fe[-1])


def test_fe_cantilever_closed_forms() -> None:
    """The FE needle on its own: tip load and load at c2 without tissue."""
    fe = FENeedle(EI, 40.0, 20.0, lambda z: np.zeros_like(z))
    sol = fe.solve(100.0, 0.0, 0.7)
    # Hermite cubics are exact for point loads at nodes; what is left is round-off of the
    # banded solve (condition number ~1e9 with 100+ elements).
    assert sol.tip_mm == pytest.approx(0.7 * 100.0**3 / (3 * EI), rel=1e-7)
    sol = fe.solve(100.0, 2.0, 0.0)
    assert sol.tip_mm == pytest.approx(2.0 * 20.0**2 * (300.0 - 20.0) / (6 * EI), rel=1e-7)
    assert sol.curvature(np.array([0.0]))[0] == pytest.approx(2.0 * 20.0 / EI, rel=1e-7)


def test_layered_tissue_stiffness() -> None:
    t = LayeredTissue(40.0, ((5.0, 0.1), (math.inf, 0.03)))
    assert t(np.array([30.0, 42.0, 46.0, 120.0])) == pytest.approx([0.0, 0.1, 0.03, 0.03])
    het = LayeredTissue(40.0, ((math.inf, 0.05),), heterogeneity=0.3, seed=3)
    k = het(np.linspace(40.0, 120.0, 801))
    assert k.min() > 0.0 and 0.2 < (k.max() - k.min()) / 0.05 < 1.2


_DEPTH = st.floats(0.0, 100.0, allow_nan=False)


@given(
    force=st.floats(-8.0, 8.0, allow_nan=False),
    start=_DEPTH,
    stop=_DEPTH,
    depths=st.lists(_DEPTH, min_size=1, max_size=40).map(sorted),
)
@example(force=-4.0, start=5.6, stop=60.0, depths=[0.0, 0.5, 5.5, 6.0, 59.5, 60.0, 60.5, 80.0])
@example(force=2.0, start=10.0, stop=10.0, depths=[9.0, 10.0, 10.0, 10.0, 11.0])  # spans of 0
def test_the_means_over_a_grid_are_each_steps_mean(
    force: float, start: float, stop: float, depths: list[float]
) -> None:
    """``ForceProfile.means_over`` (the model runs' forces at once) gives, step for step,
    exactly what ``mean_over`` gives, including a step of no length (the force at its end)."""
    profile = ForceProfile(force, start, stop)
    got = profile.means_over(np.array(depths))
    want = [profile.mean_over(a, b) for a, b in itertools.pairwise(depths)]
    assert got.tolist() == want
