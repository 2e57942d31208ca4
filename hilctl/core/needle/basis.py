"""The Ritz shape functions (paper Eq 7–10, spec §2): the clamped-free cantilever eigenmodes,
scaled so that qᵢ(1) = 1, and the flexural rigidity of a tube.

The textbook form of qᵢ subtracts sinh from cosh and loses every digit from about i = 12; here
cosh(βx) − σ sinh(βx) is written as ½[(1 − σ)e^{βx} + (1 + σ)e^{−βx}] with 1 − σ computed
without cancellation, which is exact in floating point up to n = 30 (β ≈ 92) and beyond.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq

FloatArray = NDArray[np.float64]

#: The first clamped-free roots of cos β cosh β = −1 (the paper's 1.857 and 4.695 are typos).
#: Only starting points: :func:`clamped_free_roots` refines them to machine precision.
CLAMPED_FREE_ROOTS_APPROX = (1.8751, 4.6941, 7.8548, 10.9955)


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
