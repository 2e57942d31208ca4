"""Rayleigh–Ritz needle model (paper Eq 6–15, spec §2).

Geometry: the needle is clamped in the guide at z = 0 (u = u' = 0), the corrective force F_l
acts at z = c2, tissue starts at z = l0 and the tip is at z = l = l0 + d for insertion depth d.
All lengths are mm, forces N, stiffness per length N/mm², flexural rigidity N·mm².

The deflection is u(z) = Σ gᵢ qᵢ(z/l) with the clamped-free cantilever eigenmodes scaled so
that qᵢ(1) = 1 (Eq 8–10). Because they are eigenmodes the bending block of Φ is diagonal,
EI ∫₀ˡ qᵢ'' qⱼ'' dz = δᵢⱼ EI βᵢ⁴ / (4 l³), and only the tissue block needs quadrature.

The textbook form of qᵢ subtracts sinh from cosh and loses every digit from about i = 12; here
cosh(βx) − σ sinh(βx) is written as ½[(1 − σ)e^{βx} + (1 + σ)e^{−βx}] with 1 − σ computed
without cancellation, which is exact in floating point up to n = 30 (β ≈ 92) and beyond.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy.optimize import brentq

FloatArray = NDArray[np.float64]
#: What every Ritz kernel takes after the loads, in this order: the basis tables q, dq, Q₁,
#: dQ₁, Q₂, dQ₂ (values and x-derivatives for Hermite interpolation), M and dM (the tissue
#: mass), the bending constants EIβ⁴/4, and the newest increment's Gauss nodes and weights.
KernelTables = tuple[
    FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray,
    FloatArray, FloatArray, FloatArray, FloatArray, FloatArray,
]  # fmt: skip

#: The first clamped-free roots of cos β cosh β = −1 (the paper's 1.857 and 4.695 are typos).
#: Only starting points: :func:`clamped_free_roots` refines them to machine precision.
CLAMPED_FREE_ROOTS_APPROX = (1.8751, 4.6941, 7.8548, 10.9955)

#: Gauss–Legendre points on the newest increment, where u_t depends on the unknown tip.
GAUSS_POINTS_NEWEST = 4

#: Intervals of the tabulated basis that the per-cycle kernel interpolates (x = z/l).
BASIS_TABLE_INTERVALS = 2048


def flexural_rigidity_n_mm2(
    youngs_modulus_mpa: float, outer_diameter_mm: float, inner_diameter_mm: float
) -> float:
    """EI of a tube: E · π (OD⁴ − ID⁴) / 64, in N·mm² (1 MPa = 1 N/mm²)."""
    return youngs_modulus_mpa * math.pi * (outer_diameter_mm**4 - inner_diameter_mm**4) / 64.0


def clamped_free_roots(n_modes: int) -> FloatArray:
    """The first ``n_modes`` roots βᵢ of cos β cosh β + 1 = 0, to machine precision.

    Solved as cos β + 1/cosh β = 0, which stays well scaled for large β.
    """
    if n_modes < 1:
        raise ValueError("n_modes must be at least 1")
    roots = np.empty(n_modes)
    for i in range(n_modes):
        guess = (
            CLAMPED_FREE_ROOTS_APPROX[i]
            if i < len(CLAMPED_FREE_ROOTS_APPROX)
            else (2 * (i + 1) - 1) * math.pi / 2
        )
        roots[i] = brentq(
            lambda b: math.cos(b) + 1.0 / math.cosh(b), guess - 0.3, guess + 0.3, xtol=1e-15
        )
    return roots


class CantileverBasis:
    """The Ritz shape functions qᵢ(x), x = z/l, with qᵢ(0) = qᵢ'(0) = 0 and qᵢ(1) = 1.

    Written in the standard eigenmode form φ = cosh βx − cos βx − σ(sinh βx − sin βx) with
    σ = (sinh β − sin β)/(cosh β + cos β), which equals the paper's bracket (Eq 8) divided by
    γᵢ; dividing by φ(1) gives the paper's normalisation kᵢ.
    """

    def __init__(self, n_modes: int) -> None:
        self.n_modes = n_modes
        self.beta = clamped_free_roots(n_modes)
        b = self.beta
        denom = np.cosh(b) + np.cos(b)
        sigma = (np.sinh(b) - np.sin(b)) / denom
        one_minus_sigma = (np.exp(-b) + np.cos(b) + np.sin(b)) / denom
        self._sigma = sigma
        self._c_plus = 0.5 * one_minus_sigma
        self._c_minus = 0.5 * (1.0 + sigma)
        self._scale = 1.0
        self._scale = 1.0 / self._phi(np.array([1.0]), 0)[0]

    def _phi(self, x: FloatArray, order: int) -> FloatArray:
        bx = np.multiply.outer(x, self.beta)
        e_plus = self._c_plus * np.exp(bx)
        e_minus = self._c_minus * np.exp(-bx)
        s, c = np.sin(bx), np.cos(bx)
        sig = self._sigma
        if order == 0:
            out = (e_plus + e_minus) - c + sig * s
        elif order == 1:
            out = self.beta * ((e_plus - e_minus) + s + sig * c)
        elif order == 2:
            out = self.beta**2 * ((e_plus + e_minus) + c - sig * s)
        elif order == 3:
            out = self.beta**3 * ((e_plus - e_minus) - s - sig * c)
        else:
            raise ValueError("derivative order must be 0..3")
        return np.asarray(out * self._scale, dtype=np.float64)

    def values(self, x: FloatArray | float, order: int = 0) -> FloatArray:
        """dᵒqᵢ/dxᵒ at ``x`` (shape ``x.shape + (n_modes,)``); order −1 and −2 are the first
        and second antiderivatives from 0 (:meth:`antiderivative`)."""
        if order < 0:
            return self.antiderivative(x, -order)
        return self._phi(np.asarray(x, dtype=np.float64), order)

    def antiderivative(self, x: FloatArray | float, times: int) -> FloatArray:
        """Q₁(x) = ∫₀ˣ qᵢ and Q₂(x) = ∫₀ˣ Q₁, in closed form (x units).

        With A = cosh βx − σ sinh βx and B = sinh βx − σ cosh βx in their stable forms:
        ∫₀ˣ φ = [B − sin βx − σ cos βx + 2σ]/β and ∫₀ˣ∫₀ φ = [A + cos βx − σ sin βx
        + 2σβx − 2]/β².
        """
        bx = np.multiply.outer(np.asarray(x, dtype=np.float64), self.beta)
        e_plus = self._c_plus * np.exp(bx)
        e_minus = self._c_minus * np.exp(-bx)
        s, c, sig, b = np.sin(bx), np.cos(bx), self._sigma, self.beta
        if times == 1:
            out = ((e_plus - e_minus) - s - sig * c + 2 * sig) / b
        elif times == 2:
            out = ((e_plus + e_minus) + c - sig * s + 2 * sig * bx - 2.0) / b**2
        else:
            raise ValueError("antiderivative of order 1 or 2 only")
        return np.asarray(out * self._scale, dtype=np.float64)

    def bending_diagonal(self, flexural_rigidity: float, free_length_mm: float) -> FloatArray:
        """EI ∫₀ˡ (qᵢ'')² dz = EI βᵢ⁴ / (4 l³), the diagonal of the bending block of Φ."""
        return flexural_rigidity * self.beta**4 / (4.0 * free_length_mm**3)


@dataclass(frozen=True)
class NeedleParams:
    """The controller's needle model parameters (spec §2 nominal values as defaults)."""

    flexural_rigidity_n_mm2: float = flexural_rigidity_n_mm2(200_000.0, 1.27, 0.84)
    guide_to_tissue_mm: float = 40.0
    guide_to_force_mm: float = 20.0
    stiffness_n_per_mm2: float = 0.05
    cutting_force_n: float = 0.3
    n_modes: int = 8


class CutPath:
    """The tissue cut path u_t(z): where the tip was when it passed z (fixed in space).

    Stored as points (z, u) in increasing z, preallocated so that appending in a control
    loop does not allocate. Between points it is linear.
    """

    def __init__(self, start_z_mm: float, start_u_mm: float = 0.0, capacity: int = 4096) -> None:
        self._z = np.empty(capacity)
        self._u = np.empty(capacity)
        self._z[0] = start_z_mm
        self._u[0] = start_u_mm
        self._n = 1

    def __len__(self) -> int:
        return self._n

    @property
    def z_mm(self) -> FloatArray:
        return self._z[: self._n]

    @property
    def u_mm(self) -> FloatArray:
        return self._u[: self._n]

    @property
    def last(self) -> tuple[float, float]:
        return float(self._z[self._n - 1]), float(self._u[self._n - 1])

    def append(self, z_mm: float, u_mm: float) -> None:
        """Add the tip position at ``z_mm`` (must be beyond the last point)."""
        if z_mm <= self._z[self._n - 1]:
            raise ValueError("cut path must grow in z")
        if self._n == self._z.size:
            self._z = np.concatenate([self._z, np.empty(self._z.size)])
            self._u = np.concatenate([self._u, np.empty(self._u.size)])
        self._z[self._n] = z_mm
        self._u[self._n] = u_mm
        self._n += 1

    def truncated(self, n_points: int) -> CutPath:
        """A copy of the first ``n_points`` points (the path as it was back then)."""
        n = max(1, min(n_points, self._n))
        other = CutPath(float(self._z[0]), float(self._u[0]), capacity=n + 64)
        other._z[:n] = self._z[:n]
        other._u[:n] = self._u[:n]
        other._n = n
        return other

    def copy(self) -> CutPath:
        other = CutPath(float(self._z[0]), float(self._u[0]), capacity=max(self._n, 16))
        other._z[: self._n] = self.z_mm
        other._u[: self._n] = self.u_mm
        other._n = self._n
        return other


@dataclass
class StepSystem:
    """The linear system of one insertion state (Eq 13–15), before the loads are chosen.

    ``phi`` is Φ with the newest cut-path increment folded in (see :meth:`RitzModel.system`),
    so that the forward model is ``phi_eff g = F_l q_c2 + F_c 1 + omega`` and the reverse
    model uses ``phi`` and ``omega + couple * δ_e``.
    """

    free_length_mm: float
    phi: FloatArray  # Φ (n×n)
    couple: FloatArray  # K ∫_new s(z) q dz: how the unknown tip enters Ω (n,)
    omega: FloatArray  # Ω with the tip-dependent part of the newest increment left out (n,)
    q_c2: FloatArray  # q(c2) (n,)


class RitzModel:
    """Forward and reverse Ritz needle model with the cut-path memory (spec §2).

    The tissue block of Φ, K ∫_{l0}^{l} q qᵀ dz, does not depend on the cut path: it is
    K·l·M(l0/l) with M(x₀) = ∫_{x₀}^1 q qᵀ dx tabulated once. Ω = K ∫ u_t q dz is exact for
    the piecewise-linear cut path: integrating by parts twice leaves boundary terms and
    Σ (slope jump)·P₂(z_k) over the knots, with P₂ the tabulated second antiderivative of q.
    (Gauss points that fall across the path's kinks made Ω noisy from step to step, and the
    planning cost rippled with the step.) The newest increment (z_prev, l], where the tip is
    still making the path, has a Gauss panel of its own. The cost of Ω grows with the knots,
    so a control loop records the cut path at a spacing of the order of the model step.
    Everything that does not depend on the state (β, σ, the tables, the bending constants)
    is computed here once; a solve is one compiled pass over the cut path.
    """

    def __init__(self, params: NeedleParams) -> None:
        self.params = params
        self.basis = CantileverBasis(params.n_modes)
        n = params.n_modes
        nodes, weights = np.polynomial.legendre.leggauss(GAUSS_POINTS_NEWEST)
        self._new_nodes = 0.5 * (nodes + 1.0)
        self._new_weights = 0.5 * weights
        b = self.basis
        # q_i and dq_i/dx on a uniform grid of x, for cubic Hermite interpolation in the
        # kernel: error <= h^4 max|q^(4)|/384, about 4e-11 at n = 8 (a test checks it).
        x = np.linspace(0.0, 1.0, BASIS_TABLE_INTERVALS + 1)
        self._table_q = np.ascontiguousarray(b.values(x, 0))
        self._table_dq = np.ascontiguousarray(b.values(x, 1) / BASIS_TABLE_INTERVALS)
        # Q₁, Q₂ (antiderivatives) with their derivatives q, Q₁, for the exact Ω integral.
        self._table_q1 = np.ascontiguousarray(b.antiderivative(x, 1))
        self._table_q2 = np.ascontiguousarray(b.antiderivative(x, 2))
        self._table_dq1 = np.ascontiguousarray(b.values(x, 0) / BASIS_TABLE_INTERVALS)
        self._table_dq2 = np.ascontiguousarray(self._table_q1 / BASIS_TABLE_INTERVALS)
        # M(x₀) = ∫_{x₀}^1 q qᵀ dx, so that the tissue block of Φ is K·l·M(l0/l) for any cut
        # path; dM/dx₀ = −q(x₀) q(x₀)ᵀ. Summed from x = 1 down, 6 Gauss points an interval.
        gx, gw = np.polynomial.legendre.leggauss(6)
        h = 1.0 / BASIS_TABLE_INTERVALS
        xs = (x[:-1, None] + 0.5 * h * (gx[None, :] + 1.0)).ravel()
        qs = b.values(xs).reshape(BASIS_TABLE_INTERVALS, gx.size, n)
        pieces = np.einsum(
            "kg,kgi,kgj->kij", np.tile(0.5 * h * gw, (BASIS_TABLE_INTERVALS, 1)), qs, qs
        )
        mass = np.zeros((BASIS_TABLE_INTERVALS + 1, n, n))
        mass[:-1] = np.cumsum(pieces[::-1], axis=0)[::-1]
        q_grid = self._table_q
        self._table_m = np.ascontiguousarray(mass.reshape(-1, n * n))
        self._table_dm = np.ascontiguousarray(
            (-np.einsum("ki,kj->kij", q_grid, q_grid) * h).reshape(-1, n * n)
        )
        self._bending_const = params.flexural_rigidity_n_mm2 * b.beta**4 / 4.0
        #: What every kernel takes after the loads (see KernelTables).
        self._kernel_tables: KernelTables = (
            self._table_q,
            self._table_dq,
            self._table_q1,
            self._table_dq1,
            self._table_q2,
            self._table_dq2,
            self._table_m,
            self._table_dm,
            self._bending_const,
            self._new_nodes,
            self._new_weights,
        )
        self._ones = np.ones(n)
        #: The tissue the solves assume: the nominal one of ``params`` unless
        #: :meth:`set_tissue` (the loop's online estimate, :mod:`hilctl.core.identify`)
        #: replaced it. Nothing else depends on it, so a change costs nothing.
        self.stiffness_n_per_mm2 = params.stiffness_n_per_mm2
        self.cutting_force_n = params.cutting_force_n

    def set_tissue(self, stiffness_n_per_mm2: float, cutting_force_n: float) -> None:
        """Solve with this tissue stiffness K and bevel force F_c from now on."""
        self.stiffness_n_per_mm2 = float(stiffness_n_per_mm2)
        self.cutting_force_n = float(cutting_force_n)

    # ------------------------------------------------------------------ assembly
    def system(self, free_length_mm: float, cut_path: CutPath) -> StepSystem:
        """Assemble Φ, Ω and the tip coupling for the tip at z = ``free_length_mm``.

        The cut path holds the tip history up to z_prev (its last point). On the newest
        increment (z_prev, l] the path is the straight line from (z_prev, u_prev) to the tip
        that is being solved for: u_t = (1 − s) u_prev + s·u(l), s = (z − z_prev)/(l − z_prev).
        Folding the u(l) part into the matrix makes the step self-consistent in one solve,
        with no fixed-point passes (spec §2 allows this choice).
        """
        p = self.params
        n = p.n_modes
        phi = np.empty((n, n))
        omega = np.empty(n)
        couple = np.empty(n)
        q_c2 = np.empty(n)
        _assemble(
            free_length_mm,
            p.guide_to_tissue_mm,
            p.guide_to_force_mm,
            self.stiffness_n_per_mm2,
            self._kernel_tables,
            cut_path.z_mm,
            cut_path.u_mm,
            phi,
            omega,
            couple,
            q_c2,
        )
        return StepSystem(free_length_mm, phi, couple, omega, q_c2)

    def run_steps(
        self, cut_path: CutPath, depths_mm: FloatArray, forces_n: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Insert through ``depths_mm`` (increasing) with ``forces_n`` during each step,
        appending each tip to ``cut_path``; returns (tips, the final g). One compiled call:
        :func:`insert` and :func:`insert_from_in_parts` step here."""
        p = self.params
        need = len(cut_path) + depths_mm.size
        if need > cut_path._z.size:
            cut_path._z = np.concatenate([cut_path._z, np.empty(need)])
            cut_path._u = np.concatenate([cut_path._u, np.empty(need)])
        tips = np.empty(depths_mm.size)
        g = np.zeros(p.n_modes)
        cut_path._n = _run_steps(
            p.guide_to_tissue_mm,
            p.guide_to_force_mm,
            self.stiffness_n_per_mm2,
            self.cutting_force_n,
            self._kernel_tables,
            cut_path._z,
            cut_path._u,
            len(cut_path),
            np.ascontiguousarray(depths_mm, dtype=np.float64),
            np.ascontiguousarray(forces_n, dtype=np.float64),
            tips,
            g,
        )
        return tips, g

    def reverse_to(self, free_length_mm: float, cut_path: CutPath, tip_target_mm: float) -> float:
        """The raw F* that puts the tip at ``tip_target_mm`` at ``free_length_mm`` from the
        measured cut path (Eq 18–19): the paper's per-cycle reverse solve, in one compiled
        call. Same result as :meth:`system` then :meth:`solve_reverse`; NaN for a singular
        system."""
        p = self.params
        return float(
            _reverse_only(
                free_length_mm,
                p.guide_to_tissue_mm,
                p.guide_to_force_mm,
                self.stiffness_n_per_mm2,
                self.cutting_force_n,
                self._kernel_tables,
                cut_path.z_mm,
                cut_path.u_mm,
                tip_target_mm,
            )
        )

    # ------------------------------------------------------------------ solves
    def solve_forward(
        self, system: StepSystem, corrective_force_n: float, cutting_force_n: float | None = None
    ) -> FloatArray:
        """Ritz coefficients g for the given loads (Eq 15). Tip deflection = Σ gᵢ."""
        fc = self.cutting_force_n if cutting_force_n is None else cutting_force_n
        return np.asarray(
            _forward(system.phi, system.omega, system.couple, system.q_c2, corrective_force_n, fc)
        )

    def solve_reverse(
        self, system: StepSystem, tip_target_mm: float, cutting_force_n: float | None = None
    ) -> tuple[float, FloatArray]:
        """The corrective force F* that puts the tip at ``tip_target_mm`` (Eq 18–19).

        The bordered system [Φ, −q(c2); 1ᵀ, 0] [g; F*] = [F_c 1 + Ω; δ_e] is solved by its
        Schur complement: with a = Φ⁻¹(F_c 1 + Ω) and b = Φ⁻¹ q(c2) (one solve, two
        right-hand sides), F* = (δ_e − 1ᵀa) / 1ᵀb and g = a + F* b. Returns (F* in N, g).
        The removal rules are applied by the caller (:mod:`hilctl.core.reverse`).
        """
        fc = self.cutting_force_n if cutting_force_n is None else cutting_force_n
        g = np.empty(self.params.n_modes)
        force = _reverse(system.phi, system.omega, system.couple, system.q_c2, tip_target_mm, fc, g)
        return float(force), g

    def deflection(self, g: FloatArray, free_length_mm: float, z_mm: FloatArray) -> FloatArray:
        """u(z) = Σ gᵢ qᵢ(z/l) in mm; zero behind the guide (z < 0)."""
        z = np.asarray(z_mm, dtype=np.float64)
        u = self.basis.values(np.clip(z, 0.0, None) / free_length_mm) @ g
        return np.where(z < 0.0, 0.0, u)

    def curvature(self, g: FloatArray, free_length_mm: float, z_mm: FloatArray) -> FloatArray:
        """κ(z) = u''(z) = Σ gᵢ qᵢ''(z/l) / l², in 1/mm; zero behind the guide."""
        z = np.asarray(z_mm, dtype=np.float64)
        k = self.basis.values(np.clip(z, 0.0, None) / free_length_mm, 2) @ g
        return np.where(z < 0.0, 0.0, k / free_length_mm**2)


@dataclass(frozen=True)
class ForceProfile:
    """Step force profile F_lc on [d_l1, d_l2] (Eq 16), depths of insertion in mm."""

    force_n: float = 0.0
    start_depth_mm: float = 0.0
    stop_depth_mm: float = 60.0

    def at(self, depth_mm: float) -> float:
        """The corrective force at insertion depth ``depth_mm``."""
        return self.force_n if self.start_depth_mm <= depth_mm <= self.stop_depth_mm else 0.0

    def mean_over(self, from_depth_mm: float, to_depth_mm: float) -> float:
        """Mean force over a step [from, to]: F_lc times the part of the step inside [d_l1, d_l2].

        Stepping with the mean keeps every step the same length and makes an insertion a
        continuous function of d_l1 and d_l2, which the planner's pattern search needs.
        """
        span = to_depth_mm - from_depth_mm
        if span <= 0.0:
            return self.at(to_depth_mm)
        overlap = min(to_depth_mm, self.stop_depth_mm) - max(from_depth_mm, self.start_depth_mm)
        return self.force_n * max(overlap, 0.0) / span

    def means_over(self, depths_mm: FloatArray) -> FloatArray:
        """:meth:`mean_over` of each step between consecutive ``depths_mm``, at once
        (a Python call per step was ~110 µs of a 120-step model run at 20 mm, 15–25 % of
        a replan's step)."""
        d = np.asarray(depths_mm, dtype=np.float64)
        start, end = d[:-1], d[1:]
        span = end - start
        overlap = np.minimum(end, self.stop_depth_mm) - np.maximum(start, self.start_depth_mm)
        inside = (self.start_depth_mm <= end) & (end <= self.stop_depth_mm)
        with np.errstate(divide="ignore", invalid="ignore"):
            mean = self.force_n * np.maximum(overlap, 0.0) / span
        return np.where(span > 0.0, mean, np.where(inside, self.force_n, 0.0))


@dataclass
class Insertion:
    """Result of a quasi-static insertion: tip per depth and the final needle state."""

    depth_mm: FloatArray
    tip_deflection_mm: FloatArray
    force_n: FloatArray  # corrective force applied during the step ending at each depth
    final_g: FloatArray
    final_free_length_mm: float
    cut_path: CutPath


def depth_grid(depth_mm: float, step_mm: float) -> FloatArray:
    """Step ends of a uniform grid from 0 to ``depth_mm``, steps at most ``step_mm``."""
    n = max(1, math.ceil(depth_mm / step_mm - 1e-9))
    return np.asarray(np.linspace(0.0, depth_mm, n + 1)[1:])


def insert_from_in_parts(
    model: RitzModel,
    cut_path: CutPath,
    from_depth_mm: float,
    to_depth_mm: float,
    step_mm: float,
    profile: ForceProfile,
    at_depths_mm: FloatArray,
    steps_per_part: int,
) -> Generator[None, None, FloatArray]:
    """Continue an insertion from a measured state: the cut path so far (not modified) and
    the depth reached; its value (``yield from``) is the tip deflection at
    ``at_depths_mm`` (interpolated between steps; depths before ``from_depth_mm`` give the
    cut path's last tip).

    ``steps_per_part`` model steps at a time (0: all at once), with a yield between parts.
    Each step solves from the cut path alone, so the parts give what one run gives, bit
    for bit. A real-time replan spreads a model run over cycles this way, so that no
    cycle's frame waits behind a whole run."""
    cut = cut_path.copy()
    span = to_depth_mm - from_depth_mm
    n = max(1, math.ceil(span / step_mm - 1e-9)) if span > 0 else 0
    depths = from_depth_mm + span * np.arange(n + 1) / max(n, 1)
    forces = profile.means_over(depths)
    tips = np.empty(n + 1)
    tips[0] = cut.last[1]
    part = steps_per_part if steps_per_part > 0 else max(n, 1)
    for a in range(1, n + 1, part):
        b = min(a + part, n + 1)
        tips[a:b], _ = model.run_steps(cut, depths[a:b], forces[a - 1 : b - 1])
        if b <= n:
            yield
    return np.asarray(np.interp(at_depths_mm, depths, tips))


def insert(
    model: RitzModel,
    depth_mm: float,
    step_mm: float,
    profile: ForceProfile,
) -> Insertion:
    """Quasi-static insertion (spec §2): at each step solve for g, append the tip to the cut path.

    The force during a step is the profile's mean over it (:meth:`ForceProfile.mean_over`).
    The scheme is first order in the step: at 0.5 mm the uncorrected tip at 80 mm is 0.4 %
    below its Δd → 0 limit.
    """
    l0 = model.params.guide_to_tissue_mm
    depths = depth_grid(depth_mm, step_mm)
    cut = CutPath(l0, 0.0, capacity=depths.size + 2)
    forces = profile.means_over(np.concatenate([[0.0], depths]))
    tips, g = model.run_steps(cut, depths, forces)
    return Insertion(depths, tips, forces, g, l0 + depth_mm, cut)


# ---------------------------------------------------------------------------------------------
# Compiled per-cycle kernels. numpy's per-call overhead (~2 µs a call on the lab PC) would put
# one reverse solve at ~50 µs; compiled, it is a few µs (``hilctl bench model``).


@njit(cache=True)
def _hermite_row(x: float, table: FloatArray, dtable: FloatArray, out: FloatArray) -> None:
    """Every mode's tabulated function at x into ``out``: cubic Hermite (dtable scaled by h)."""
    t = x * (table.shape[0] - 1)
    k = min(max(int(t), 0), table.shape[0] - 2)
    s = t - k
    s2 = s * s
    h00 = (1.0 + 2.0 * s) * (1.0 - s) * (1.0 - s)
    h10 = s * (1.0 - s) * (1.0 - s)
    h01 = s2 * (3.0 - 2.0 * s)
    h11 = s2 * (s - 1.0)
    for i in range(out.size):
        out[i] = (
            h00 * table[k, i] + h10 * dtable[k, i] + h01 * table[k + 1, i] + h11 * dtable[k + 1, i]
        )


@njit(cache=True)
def _assemble(
    l: float,
    l0: float,
    c2: float,
    K: float,
    tables: KernelTables,
    cut_z: FloatArray,
    cut_u: FloatArray,
    phi: FloatArray,
    omega: FloatArray,
    couple: FloatArray,
    q_c2: FloatArray,
) -> None:
    (
        table_q, table_dq, table_q1, table_dq1, table_q2, table_dq2, table_m, table_dm,
        bending_const, new_nodes, new_weights,
    ) = tables  # fmt: skip
    n = omega.size
    phi[:, :] = 0.0
    omega[:] = 0.0
    couple[:] = 0.0
    for i in range(n):
        phi[i, i] = bending_const[i] / l**3
    q = np.empty(n)
    last = cut_z.size - 1
    z_prev = cut_z[last]
    u_prev = cut_u[last]
    if K != 0.0 and l > l0:
        # Tissue block of Φ over all of [l0, l]: K·l·M(l0/l), one table look-up.
        mrow = np.empty(n * n)
        _hermite_row(l0 / l, table_m, table_dm, mrow)
        for i in range(n):
            for j in range(n):
                phi[i, j] += K * l * mrow[i * n + j]
        z_prev = min(max(z_prev, l0), l)
        span = z_prev - l0
        if span > 0.0:
            # Ω exactly for the piecewise-linear path: with P1 = l·Q1(z/l), P2 = l²·Q2(z/l),
            # ∫ u q dz = [u P1 − u' P2] over the ends + Σ_interior (s_k − s_{k−1}) P2(z_k).
            p = np.empty(n)
            slope_prev = 0.0
            for k in range(last):
                slope = (cut_u[k + 1] - cut_u[k]) / (cut_z[k + 1] - cut_z[k])
                zk = cut_z[k]
                if k == 0:
                    _hermite_row(zk / l, table_q1, table_dq1, p)
                    for i in range(n):
                        omega[i] -= l * cut_u[0] * p[i]
                    _hermite_row(zk / l, table_q2, table_dq2, p)
                    for i in range(n):
                        omega[i] += l * l * slope * p[i]
                else:
                    _hermite_row(zk / l, table_q2, table_dq2, p)
                    jump = (slope - slope_prev) * l * l
                    for i in range(n):
                        omega[i] += jump * p[i]
                slope_prev = slope
            _hermite_row(z_prev / l, table_q1, table_dq1, p)
            for i in range(n):
                omega[i] += l * u_prev * p[i]
            _hermite_row(z_prev / l, table_q2, table_dq2, p)
            for i in range(n):
                omega[i] -= l * l * slope_prev * p[i]
            for i in range(n):
                omega[i] *= K
        new = l - z_prev
        if new > 0.0:
            for k in range(new_nodes.size):
                s = new_nodes[k]
                z = z_prev + new * s
                w = K * new * new_weights[k]
                _hermite_row(z / l, table_q, table_dq, q)
                for i in range(n):
                    wq = w * q[i]
                    omega[i] += wq * (1.0 - s) * u_prev
                    couple[i] += wq * s
    _hermite_row(c2 / l, table_q, table_dq, q_c2)


@njit(cache=True)
def _forward(
    phi: FloatArray,
    omega: FloatArray,
    couple: FloatArray,
    q_c2: FloatArray,
    force: float,
    fc: float,
) -> FloatArray:
    n = omega.size
    a = phi.copy()
    for i in range(n):
        for j in range(n):
            a[i, j] -= couple[i]
    g: FloatArray = np.linalg.solve(a, force * q_c2 + fc + omega).astype(np.float64)
    return g


@njit(cache=True)
def _reverse(
    phi: FloatArray,
    omega: FloatArray,
    couple: FloatArray,
    q_c2: FloatArray,
    target: float,
    fc: float,
    g: FloatArray,
) -> float:
    n = omega.size
    rhs = np.empty((n, 2))
    for i in range(n):
        rhs[i, 0] = fc + omega[i] + couple[i] * target
        rhs[i, 1] = q_c2[i]
    sol = np.linalg.solve(phi, rhs)
    sa = 0.0
    sb = 0.0
    for i in range(n):
        sa += sol[i, 0]
        sb += sol[i, 1]
    force = (target - sa) / sb
    for i in range(n):
        g[i] = sol[i, 0] + force * sol[i, 1]
    return force


@njit(cache=True)
def _run_steps(
    l0: float,
    c2: float,
    stiffness: float,
    fc: float,
    tables: KernelTables,
    cut_z: FloatArray,
    cut_u: FloatArray,
    n_cut: int,
    depths: FloatArray,
    forces: FloatArray,
    tips: FloatArray,
    g: FloatArray,
) -> int:
    """A quasi-static insertion: per step assemble, solve forward, append the tip to the cut
    path (capacity checked by the caller). Returns the cut path's new length."""
    n = g.size
    phi = np.empty((n, n))
    omega = np.empty(n)
    couple = np.empty(n)
    q_c2 = np.empty(n)
    for k in range(depths.size):
        l = l0 + depths[k]
        _assemble(
            l, l0, c2, stiffness, tables, cut_z[:n_cut], cut_u[:n_cut], phi, omega, couple, q_c2
        )
        step_g = _forward(phi, omega, couple, q_c2, forces[k], fc)
        tip = 0.0
        for i in range(n):
            g[i] = step_g[i]
            tip += step_g[i]
        tips[k] = tip
        if l > cut_z[n_cut - 1]:
            cut_z[n_cut] = l
            cut_u[n_cut] = tip
            n_cut += 1
    return n_cut


@njit(cache=True)
def _reverse_only(
    l: float,
    l0: float,
    c2: float,
    stiffness: float,
    fc: float,
    tables: KernelTables,
    cut_z: FloatArray,
    cut_u: FloatArray,
    target: float,
) -> float:
    """The reverse F* for ``target`` on one assembled system (NaN if singular)."""
    n = tables[0].shape[1]
    phi = np.empty((n, n))
    omega = np.empty(n)
    couple = np.empty(n)
    q_c2 = np.empty(n)
    _assemble(l, l0, c2, stiffness, tables, cut_z, cut_u, phi, omega, couple, q_c2)
    g = np.empty(n)
    f_star = _reverse(phi, omega, couple, q_c2, target, fc, g)
    return f_star if np.isfinite(f_star) else np.nan
