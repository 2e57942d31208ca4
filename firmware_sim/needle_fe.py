"""Finite-element needle in tissue: the plant's needle (spec §3).

An Euler–Bernoulli beam of Hermite cubic elements, clamped at the guide (z = 0), on a Winkler
foundation of tissue springs k(z) from z = l0 to the tip. This is deliberately a different
discretisation from the controller's Ritz model (``hilctl.core.needle``): nodal unknowns
(w, θ) on a mesh instead of global eigenmodes, a banded solve instead of a dense one, and a
tissue stiffness that may vary along z (layers, heterogeneity) where the model knows only K.

The insertion rule is the same physical rule: the tissue cut path is where the tip was when it
passed z; on the newest increment it runs straight from the previous tip to the current one,
folded into the matrix so that each step is self-consistent in one solve.

Units: mm, N, N/mm² (stiffness per unit length), N·mm² (EI).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dgbsv

FloatArray = NDArray[np.float64]
StiffnessField = Callable[[FloatArray], FloatArray]

#: Gauss points per element: exact for the Hermite mass term (degree 6) with linear k and u_t.
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(4)
_GAUSS_S = 0.5 * (_GAUSS_X + 1.0)
_GAUSS_WS = 0.5 * _GAUSS_W


def _hermite(s: FloatArray, h: float | FloatArray) -> FloatArray:
    """Hermite cubic shape functions at local s ∈ [0, 1]: columns (w₁, θ₁, w₂, θ₂)."""
    s = np.asarray(s)
    h = np.asarray(h)
    n1 = 1 - 3 * s**2 + 2 * s**3
    n2 = h * (s - 2 * s**2 + s**3)
    n3 = 3 * s**2 - 2 * s**3
    n4 = h * (-(s**2) + s**3)
    return np.stack(np.broadcast_arrays(n1, n2, n3, n4), axis=-1)


def _hermite_dd(s: FloatArray, h: float | FloatArray) -> FloatArray:
    """Second z-derivatives of the Hermite shape functions (1/mm²), same layout."""
    s = np.asarray(s)
    h = np.asarray(h)
    d1 = (-6 + 12 * s) / h**2
    d2 = (-4 + 6 * s) / h
    d3 = (6 - 12 * s) / h**2
    d4 = (-2 + 6 * s) / h
    return np.stack(np.broadcast_arrays(d1, d2, d3, d4), axis=-1)


@dataclass(frozen=True)
class LayeredTissue:
    """Tissue stiffness k(z) in N/mm², layered from the tissue surface inward.

    ``layers`` are (thickness_mm, stiffness_n_per_mm2) from the surface; the last layer extends
    to the end. ``heterogeneity`` is the relative amplitude of a smooth seeded variation along
    depth (sum of three sines of 6–25 mm wavelength), 0 for a homogeneous layer.
    """

    surface_z_mm: float
    layers: tuple[tuple[float, float], ...]
    heterogeneity: float = 0.0
    seed: int = 0
    _phases: tuple[float, ...] = field(default=(), repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.layers:
            raise ValueError("at least one tissue layer is needed")
        rng = np.random.default_rng(self.seed)
        object.__setattr__(self, "_phases", tuple(rng.uniform(0, 2 * math.pi, 3)))

    @classmethod
    def homogeneous(cls, surface_z_mm: float, stiffness_n_per_mm2: float) -> LayeredTissue:
        return cls(surface_z_mm, ((math.inf, stiffness_n_per_mm2),))

    def boundaries_mm(self) -> list[float]:
        """z of the interfaces between layers (mesh nodes are put there)."""
        out, z = [], self.surface_z_mm
        for thickness, _ in self.layers[:-1]:
            z += thickness
            out.append(z)
        return out

    def __call__(self, z_mm: FloatArray) -> FloatArray:
        z = np.asarray(z_mm, dtype=np.float64)
        k = np.full(z.shape, self.layers[-1][1])
        top = self.surface_z_mm
        edge = top
        assigned = np.zeros(z.shape, dtype=bool)
        for thickness, stiffness in self.layers[:-1]:
            inside = (~assigned) & (z < edge + thickness)
            k[inside] = stiffness
            assigned |= inside
            edge += thickness
        if self.heterogeneity:
            depth = z - top
            wave = sum(
                math.sqrt(1 / 3) * np.sin(2 * math.pi * depth / lam + ph)
                for lam, ph in zip((25.0, 11.0, 6.0), self._phases, strict=True)
            )
            k = k * (1.0 + self.heterogeneity * wave)
        return np.where(z < top, 0.0, k)


@dataclass(frozen=True)
class TissueLaw:
    """The tissue's reaction per unit length, beyond the Winkler spring the model assumes::

        q = K(z)·s(δ)·(δ − f·ε),    s(δ) = 1 + (δ/δ_s)²,    dε/dt = (δ − ε)/τ

    δ = w − u_t is the needle's deflection into the tissue from the cut path. ``stiffening_mm``
    is δ_s (0: s = 1, linear). ``relaxation_fraction`` f and ``relaxation_time_s`` τ make the
    tissue a standard linear solid: a spring (1 − f)K beside a Maxwell arm fK whose dashpot
    has moved ε; under a held δ, q = K·δ·((1 − f) + f·e^(−t/τ)). The relaxation is an
    effective rest position u_t + f·ε, so that the solve stays linear in the loads.
    """

    stiffening_mm: float = 0.0
    relaxation_fraction: float = 0.0
    relaxation_time_s: float = 1.0

    @property
    def linear_elastic(self) -> bool:
        return not self.stiffening_mm and not self.relaxation_fraction

    def secant(self, delta_mm: FloatArray) -> FloatArray:
        """s(δ): the secant stiffness over K."""
        if not self.stiffening_mm:
            return np.ones_like(delta_mm)
        return np.asarray(1.0 + (delta_mm / self.stiffening_mm) ** 2)

    def relax(self, creep_mm: FloatArray, delta_mm: FloatArray, dt_s: float) -> FloatArray:
        """ε after ``dt_s`` with δ held over it (the exact solution of dε/dt = (δ − ε)/τ)."""
        return np.asarray(
            delta_mm + (creep_mm - delta_mm) * math.exp(-dt_s / self.relaxation_time_s)
        )

    def reaction(
        self, stiffness: FloatArray, delta_mm: FloatArray, creep_mm: FloatArray
    ) -> FloatArray:
        """q (N/mm) at points with stiffness K, deflection δ and dashpot ε."""
        f = self.relaxation_fraction
        return np.asarray(stiffness * self.secant(delta_mm) * (delta_mm - f * creep_mm))


@dataclass
class FESolution:
    """Nodal solution of one step: node z (mm), deflection w (mm), slope θ (rad)."""

    z_mm: FloatArray
    w_mm: FloatArray
    theta: FloatArray

    @property
    def tip_mm(self) -> float:
        return float(self.w_mm[-1])

    def deflection(self, z_mm: FloatArray | float) -> FloatArray:
        """w(z) by the element's own cubic; zero behind the guide."""
        z, e, s, h = self._locate(z_mm)
        n = _hermite(s, h)
        dofs = np.stack([self.w_mm[e], self.theta[e], self.w_mm[e + 1], self.theta[e + 1]], -1)
        return np.where(z < 0.0, 0.0, np.sum(n * dofs, axis=-1))

    def curvature(self, z_mm: FloatArray | float) -> FloatArray:
        """w''(z) in 1/mm (linear within an element); zero behind the guide."""
        z, e, s, h = self._locate(z_mm)
        b = _hermite_dd(s, h)
        dofs = np.stack([self.w_mm[e], self.theta[e], self.w_mm[e + 1], self.theta[e + 1]], -1)
        return np.where(z < 0.0, 0.0, np.sum(b * dofs, axis=-1))

    def curvature_ends(self) -> tuple[FloatArray, FloatArray]:
        """w'' at the start and at the end of each element (it is linear in between)."""
        h = np.diff(self.z_mm)
        w1, t1, w2, t2 = self.w_mm[:-1], self.theta[:-1], self.w_mm[1:], self.theta[1:]
        chord = 6.0 * (w2 - w1) / h**2
        left = chord - (4.0 * t1 + 2.0 * t2) / h
        right = -chord + (2.0 * t1 + 4.0 * t2) / h
        return left, right

    def _locate(
        self, z_mm: FloatArray | float
    ) -> tuple[FloatArray, NDArray[np.intp], FloatArray, FloatArray]:
        z = np.asarray(z_mm, dtype=np.float64)
        zc = np.clip(z, self.z_mm[0], self.z_mm[-1])
        e = np.clip(np.searchsorted(self.z_mm, zc, side="right") - 1, 0, self.z_mm.size - 2)
        h = self.z_mm[e + 1] - self.z_mm[e]
        return z, e, (zc - self.z_mm[e]) / h, h


@dataclass
class _System:
    """One step's assembled banded system (clamped dofs still in) and its unloaded load
    vector."""

    z: FloatArray
    zg: FloatArray
    kg: FloatArray
    z_prev: float
    l: float
    ndof: int
    tip_dof: int
    i_c2: int
    lower: int
    upper: int
    work: FloatArray
    rhs: FloatArray

    def solve(self, rhs: FloatArray) -> FloatArray:
        """The nodal solution (clamped dofs included) for each column of ``rhs``; the
        factorisation overwrites the system, so once per system."""
        # scipy.linalg.solve_banded's own gbsv call, without its checks and copies (a large
        # share of every solve): the same LAPACK routine on the same numbers.
        _, _, x, info = dgbsv(self.lower, self.upper, self.work[:, 2:], rhs[2:], overwrite_ab=True)
        if info > 0:
            raise np.linalg.LinAlgError("singular matrix")
        return np.concatenate([np.zeros((2, x.shape[1])), x])


class FENeedle:
    """The needle in tissue as a finite-element beam with the cut-path memory.

    Call :meth:`step` with each new free length (tip position) in increasing order; it solves
    the static equilibrium with the loads of that step and appends the tip to the cut path.
    """

    def __init__(
        self,
        flexural_rigidity_n_mm2: float,
        guide_to_tissue_mm: float,
        guide_to_force_mm: float,
        tissue: StiffnessField,
        air_elements: int = 100,
        tissue_element_mm: float = 0.5,
        extra_nodes_mm: Sequence[float] = (),
        law: TissueLaw | None = None,
    ) -> None:
        if not 0.0 < guide_to_force_mm < guide_to_tissue_mm:
            raise ValueError("need 0 < c2 < l0")
        self.EI = flexural_rigidity_n_mm2
        self.l0 = guide_to_tissue_mm
        self.c2 = guide_to_force_mm
        self.tissue = tissue
        self.tissue_element_mm = tissue_element_mm
        n_a = max(2, round(air_elements * self.c2 / self.l0))
        n_b = max(2, air_elements - n_a)
        self._air_nodes = np.concatenate(
            [np.linspace(0.0, self.c2, n_a + 1), np.linspace(self.c2, self.l0, n_b + 1)[1:]]
        )
        self._extra = np.asarray(sorted(extra_nodes_mm), dtype=np.float64)
        self.cut_z = [self.l0]
        self.cut_u = [0.0]
        self.solution: FESolution | None = None
        self.law = law or TissueLaw()
        # The tissue's state at each cut-path point (a nonlinear or viscoelastic law only):
        # δ as the last settle saw it (it sets s(δ) of the next solves) and the dashpot ε.
        self._delta = [0.0]
        self._creep = [0.0]
        self._cut_key: tuple[int, ...] = ()
        self._cut: tuple[FloatArray, FloatArray] = (np.empty(0), np.empty(0))

    @property
    def n_elements(self) -> int:
        return 0 if self.solution is None else self.solution.z_mm.size - 1

    def _mesh(self, l: float) -> FloatArray:
        z_prev = min(max(self.cut_z[-1], self.l0), l)
        parts = [self._air_nodes]
        span = z_prev - self.l0
        if span > 0:
            n = max(1, math.ceil(span / self.tissue_element_mm - 1e-9))
            parts.append(np.linspace(self.l0, z_prev, n + 1)[1:])
        if l - z_prev > 1e-12:
            n = max(1, math.ceil((l - z_prev) / self.tissue_element_mm - 1e-9))
            parts.append(np.linspace(z_prev, l, n + 1)[1:])
        inside = self._extra[(self._extra > self.l0) & (self._extra < z_prev)]
        z = np.concatenate([*parts, inside])
        if inside.size:  # else the parts are in order already (np.unique would return them)
            z = np.unique(z)
        keep = np.concatenate([[True], np.diff(z) > 1e-9])
        return np.asarray(z[keep])

    def solve(
        self, free_length_mm: float, corrective_force_n: float, cutting_force_n: float
    ) -> FESolution:
        """Static solution at tip position ``free_length_mm`` without recording the tip."""
        return self.solve_cases(free_length_mm, [(corrective_force_n, cutting_force_n)])[0]

    def solve_cases(
        self, free_length_mm: float, loads: list[tuple[float, float]]
    ) -> list[FESolution]:
        """One factorisation, one solution per (corrective force, cutting force) pair."""
        system = self._system(free_length_mm)
        rhs_all = np.repeat(system.rhs[:, None], len(loads), axis=1)
        for k, (force, cutting) in enumerate(loads):
            rhs_all[2 * system.i_c2, k] += force
            rhs_all[system.tip_dof, k] += cutting
        x = system.solve(rhs_all)
        return [
            FESolution(system.z, x[0::2, k].copy(), x[1::2, k].copy()) for k in range(len(loads))
        ]

    def solve_tangent(
        self, free_length_mm: float, rest_du: FloatArray, newest_du: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The change of the unloaded solution at ``free_length_mm`` per column of a change
        of the tissue's rest path: ``rest_du`` (cut-path points × columns) moves each
        cut-path point's rest position (the cut path, and a relaxed tissue's f·ε with it),
        ``newest_du`` (columns) the newest cut point, where the newest increment starts.
        Returns (z, Δw, Δθ), nodes × columns.

        The solution is linear in the rest path for the stiffness the tissue has now: a
        stiffening tissue's secant is held at its last settled δ (its own change with δ is
        left out, :mod:`firmware_sim.tangent`)."""
        system = self._system(free_length_mm)
        cz, _ = self._cut_arrays()
        cols = np.asarray(rest_du, dtype=np.float64)
        ut = _interp_columns(system.zg, cz, cols)
        rhs = np.zeros((system.ndof, cols.shape[1]))
        newest = np.asarray(newest_du, dtype=np.float64)
        _tangent_rhs(system.z, system.kg, system.z_prev, system.l, ut, newest, rhs)
        x = system.solve(rhs)
        return system.z, x[0::2], x[1::2]

    def _system(self, free_length_mm: float) -> _System:
        """The banded system of the step at ``free_length_mm`` for the tissue's state now."""
        l = free_length_mm
        if l < self.l0:
            raise ValueError("free length below the tissue surface")
        z = self._mesh(l)
        ne = z.size - 1
        h = np.diff(z)
        ndof = 2 * (ne + 1)
        z_prev = min(max(self.cut_z[-1], self.l0), l)
        u_prev = self.cut_u[-1]
        cz, cu = self._cut_arrays()

        zg = z[:-1, None] + h[:, None] * _GAUSS_S[None, :]  # (ne, 4) Gauss points
        kg = np.ascontiguousarray(self.tissue(zg) * (zg > self.l0))
        if self.law.stiffening_mm:  # the secant stiffness at the last settled δ
            kg = np.ascontiguousarray(kg * self.law.secant(np.interp(zg, cz, self._delta)))
        if self.law.relaxation_fraction:  # the relaxed rest position u_t + f·ε
            cu = cu + self.law.relaxation_fraction * np.asarray(self._creep)
        # Elements on the newest increment couple to the tip: the band reaches the tip dof.
        in_new = np.any(zg > z_prev + 1e-12, axis=1)
        first_new = int(np.argmax(in_new)) if in_new.any() else ne
        tip_dof = ndof - 2
        upper = max(3, tip_dof - 2 * first_new)
        lower = 3
        # LAPACK's gbsv layout: ``lower`` rows of room for the factorisation over the band.
        work = np.zeros((2 * lower + upper + 1, ndof))
        ab = work[lower:]
        rhs = np.zeros(ndof)
        ut = np.interp(zg, cz, cu)  # the cut path at the Gauss points behind the newest step
        _assemble_banded(z, kg, self.EI, z_prev, u_prev, l, ut, upper, ab, rhs)
        i_c2 = int(np.argmin(np.abs(z - self.c2)))
        return _System(z, zg, kg, z_prev, l, ndof, tip_dof, i_c2, lower, upper, work, rhs)

    def _cut_arrays(self) -> tuple[FloatArray, FloatArray]:
        """The cut path as arrays, made again only when it has grown (or been replaced)."""
        key = (id(self.cut_z), len(self.cut_z), id(self.cut_u), len(self.cut_u))
        if self._cut_key != key:
            self._cut_key = key
            self._cut = (np.asarray(self.cut_z), np.asarray(self.cut_u))
        return self._cut

    def record_tip(self, free_length_mm: float, tip_mm: float) -> None:
        """Append a tip to the cut path (when the caller has the solution already)."""
        if free_length_mm > self.cut_z[-1] + 1e-12:
            self.cut_z.append(free_length_mm)
            self.cut_u.append(tip_mm)
            self._delta.append(0.0)  # fresh tissue: no deflection into it, nothing relaxed
            self._creep.append(0.0)

    def settle(self, sol: FESolution, dt_s: float) -> None:
        """The tissue's state with the needle at ``sol`` for ``dt_s``: δ at every cut-path
        point (the next solves' s(δ)) and the dashpots advanced. Only for a law that is not
        linear elastic; a no-op otherwise."""
        if self.law.linear_elastic:
            return
        delta = sol.deflection(np.asarray(self.cut_z)) - np.asarray(self.cut_u)
        self._delta = list(delta)
        if self.law.relaxation_fraction:
            self._creep = list(self.law.relax(np.asarray(self._creep), delta, dt_s))

    def tissue_reaction(self, sol: FESolution) -> FloatArray:
        """q (N/mm) at the cut-path points with the needle at ``sol`` (for tests)."""
        cz = np.asarray(self.cut_z)
        delta = sol.deflection(cz) - np.asarray(self.cut_u)
        return self.law.reaction(self.tissue(cz), delta, np.asarray(self._creep))

    def step(
        self, free_length_mm: float, corrective_force_n: float, cutting_force_n: float
    ) -> float:
        """Solve at ``free_length_mm``, append the tip to the cut path; returns the tip (mm)."""
        sol = self.solve(free_length_mm, corrective_force_n, cutting_force_n)
        self.solution = sol
        self.record_tip(free_length_mm, sol.tip_mm)
        return sol.tip_mm


@numba.njit(cache=True)
def _assemble_banded(
    z: FloatArray,
    kg: FloatArray,
    ei: float,
    z_prev: float,
    u_prev: float,
    l: float,
    ut: FloatArray,
    upper: int,
    ab: FloatArray,
    rhs: FloatArray,
) -> None:
    """Banded stiffness (LAPACK layout, clamped dofs still in) and load vector, in place.

    Per element: the beam block EI/h³·[12 6h −12 6h; …], plus the tissue springs by 4-point
    Gauss with the cut path u_t on the right-hand side. On the newest increment (z > z_prev)
    u_t = (1 − s)·u_prev + s·w_tip; the w_tip part is moved into the tip dof's column.
    """
    ne = z.size - 1
    tip_dof = 2 * ne
    span = l - z_prev if l - z_prev > 0.0 else 1.0
    base = np.array(
        [[12.0, 6.0, -12.0, 6.0], [6.0, 4.0, -6.0, 2.0], [-12.0, -6.0, 12.0, -6.0],
         [6.0, 2.0, -6.0, 4.0]]
    )  # fmt: skip
    ke = np.empty((4, 4))
    hp = np.empty(4)
    n = np.empty(4)
    fe = np.empty(4)
    couple = np.empty(4)
    for e in range(ne):
        h = z[e + 1] - z[e]
        c = ei / h**3
        hp[0], hp[1], hp[2], hp[3] = 1.0, h, 1.0, h
        for a in range(4):
            fe[a] = 0.0
            couple[a] = 0.0
            for b in range(4):
                ke[a, b] = base[a, b] * c * hp[a] * hp[b]
        coupled = False
        for g in range(_GAUSS_S.size):
            s = _GAUSS_S[g]
            kw = kg[e, g] * h * _GAUSS_WS[g]
            if kw == 0.0:
                continue
            n[0] = 1.0 - 3.0 * s**2 + 2.0 * s**3
            n[1] = h * (s - 2.0 * s**2 + s**3)
            n[2] = 3.0 * s**2 - 2.0 * s**3
            n[3] = h * (-(s**2) + s**3)
            zg = z[e] + h * s
            if zg > z_prev + 1e-12:
                s_new = (zg - z_prev) / span
                ut_fixed = (1.0 - s_new) * u_prev
                coupled = True
            else:
                s_new = 0.0
                ut_fixed = ut[e, g]  # the cut path there (np.interp, by the caller)
            for a in range(4):
                fe[a] += kw * ut_fixed * n[a]
                couple[a] += kw * s_new * n[a]
                for b in range(4):
                    ke[a, b] += kw * n[a] * n[b]
        for a in range(4):
            row = 2 * e + a
            rhs[row] += fe[a]
            for b in range(4):
                ab[upper + a - b, 2 * e + b] += ke[a, b]
            if coupled:
                ab[upper + row - tip_dof, tip_dof] -= couple[a]


def _interp_columns(zg: FloatArray, cz: FloatArray, cols: FloatArray) -> FloatArray:
    """np.interp(zg, cz, column) for every column at once: (ne, 4, columns)."""
    flat = zg.ravel()
    j = np.clip(np.searchsorted(cz, flat, side="right") - 1, 0, max(cz.size - 2, 0))
    if cz.size < 2:
        return np.broadcast_to(cols[0], (*zg.shape, cols.shape[1])).copy()
    t = np.clip((flat - cz[j]) / (cz[j + 1] - cz[j]), 0.0, 1.0)[:, None]
    out = (1.0 - t) * cols[j] + t * cols[j + 1]
    return np.ascontiguousarray(out.reshape(*zg.shape, cols.shape[1]))


@numba.njit(cache=True)
def _tangent_rhs(
    z: FloatArray, kg: FloatArray, z_prev: float, l: float, ut: FloatArray, u_prev: FloatArray,
    rhs: FloatArray,
) -> None:  # fmt: skip
    """The load vector of :func:`_assemble_banded` for rest paths given per column (``ut``
    at the Gauss points, ``u_prev`` the newest cut point's), without the matrix."""
    ne = z.size - 1
    span = l - z_prev if l - z_prev > 0.0 else 1.0
    n = np.empty(4)
    for e in range(ne):
        h = z[e + 1] - z[e]
        for g in range(_GAUSS_S.size):
            kw = kg[e, g] * h * _GAUSS_WS[g]
            if kw == 0.0:
                continue
            s = _GAUSS_S[g]
            n[0] = 1.0 - 3.0 * s**2 + 2.0 * s**3
            n[1] = h * (s - 2.0 * s**2 + s**3)
            n[2] = 3.0 * s**2 - 2.0 * s**3
            n[3] = h * (-(s**2) + s**3)
            zg = z[e] + h * s
            new = zg > z_prev + 1e-12
            s_new = (zg - z_prev) / span
            for c in range(rhs.shape[1]):
                u = (1.0 - s_new) * u_prev[c] if new else ut[e, g, c]
                for a in range(4):
                    rhs[2 * e + a, c] += kw * u * n[a]


def deflection_columns(
    z_nodes: FloatArray, w: FloatArray, theta: FloatArray, points_mm: FloatArray
) -> FloatArray:
    """:meth:`FESolution.deflection` for nodal solutions given per column (nodes ×
    columns): w at ``points_mm`` × columns."""
    sol = FESolution(z_nodes, w[:, 0], theta[:, 0])
    z, e, s, h = sol._locate(points_mm)
    n = _hermite(s, h)  # points × 4
    out = (
        n[:, 0, None] * w[e] + n[:, 1, None] * theta[e]
        + n[:, 2, None] * w[e + 1] + n[:, 3, None] * theta[e + 1]
    )  # fmt: skip
    return np.where((z < 0.0)[:, None], 0.0, out)
