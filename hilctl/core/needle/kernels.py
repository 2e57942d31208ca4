"""The Ritz model's compiled per-cycle kernels: the system's assembly with Hermite
interpolation of the tabulated basis, the forward and reverse solves (Eq 13–15, 18–19), and
whole runs of quasi-static steps. numpy's per-call overhead, over the many small arrays of a
solve, would put one reverse solve near spec §8's 50 µs budget; compiled, it is well inside
it (``hilctl bench model``)."""

from __future__ import annotations

import numpy as np
from numba import njit

from hilctl.core.needle.basis import FloatArray

#: What every Ritz kernel takes after the loads, in this order: the basis tables q, dq, Q₁,
#: dQ₁, Q₂, dQ₂ (values and x-derivatives for Hermite interpolation), M and dM (the tissue
#: mass), the bending constants EIβ⁴/4, and the newest increment's Gauss nodes and weights.
KernelTables = tuple[
    FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray,
    FloatArray, FloatArray, FloatArray, FloatArray, FloatArray,
]  # fmt: skip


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
def assemble(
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
def forward(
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
def reverse(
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
def run_steps(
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
        assemble(
            l, l0, c2, stiffness, tables, cut_z[:n_cut], cut_u[:n_cut], phi, omega, couple, q_c2
        )
        step_g = forward(phi, omega, couple, q_c2, forces[k], fc)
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
def reverse_only(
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
    assemble(l, l0, c2, stiffness, tables, cut_z, cut_u, phi, omega, couple, q_c2)
    g = np.empty(n)
    f_star = reverse(phi, omega, couple, q_c2, target, fc, g)
    return f_star if np.isfinite(f_star) else np.nan
