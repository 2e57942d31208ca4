"""The Rayleigh–Ritz needle model (paper Eq 6–15, spec §2): the linear system Φ g = F_l q(c2)
+ F_c 1 + Ω at a depth, its forward and reverse solves, and one quasi-static step.

Geometry: the needle is clamped in the guide at z = 0 (u = u' = 0), the corrective force F_l
acts at z = c2, tissue starts at z = l0 and the tip is at z = l = l0 + d for insertion depth d.
Because the basis functions are eigenmodes the bending block of Φ is diagonal, EI ∫₀ˡ qᵢ''
qⱼ'' dz = δᵢⱼ EI βᵢ⁴ / (4 l³), and only the tissue block needs quadrature.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hilctl.core.needle.basis import CantileverBasis, FloatArray, flexural_rigidity_n_mm2
from hilctl.core.needle.cut_path import CutPath
from hilctl.core.needle.kernels import (
    KernelTables,
    assemble,
    forward,
    reverse,
    reverse_only,
    run_steps,
)

#: Gauss–Legendre points on the newest increment, where u_t depends on the unknown tip.
GAUSS_POINTS_NEWEST = 4

#: Intervals of the tabulated basis that the per-cycle kernel interpolates (x = z/l).
BASIS_TABLE_INTERVALS = 2048


@dataclass(frozen=True)
class NeedleParams:
    """The controller's needle model parameters (spec §2 nominal values as defaults)."""

    flexural_rigidity_n_mm2: float = flexural_rigidity_n_mm2(200_000.0, 1.27, 0.84)
    guide_to_tissue_mm: float = 40.0
    guide_to_force_mm: float = 20.0
    stiffness_n_per_mm2: float = 0.05
    cutting_force_n: float = 0.3
    n_modes: int = 8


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
        assemble(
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
        cut_path._n = run_steps(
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
            reverse_only(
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
            forward(system.phi, system.omega, system.couple, system.q_c2, corrective_force_n, fc)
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
        force = reverse(system.phi, system.omega, system.couple, system.q_c2, tip_target_mm, fc, g)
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
