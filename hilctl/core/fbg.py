"""FBG shape sensing: wavelengths → strains → curvatures → tip deflection (spec §4).

Convention: x is the model's bending plane (positive u); a fibre's angle θ is measured from
+x; at radius r its strain is ε = −r(κₓ cos θ + κ_y sin θ) + ε₀, with κₓ = u''(z), and its
Bragg wavelength λ = λ₀(1 + (1 − p_e) ε) + S_T ΔT. A grating still behind the guide (z < 0)
sees no bending.

Common mode: ε₀ (axial strain) and the temperature term are the same in every fibre at a
grating (give all fibres the same λ₀ at a position and S_T ΔT cancels exactly); they are
removed by least squares with an intercept, ε_i = ε̄ − r(κₓ cos θ_i + κ_y sin θ_i).

Tip: u(l) = ∫₀ˡ (l − z) κ(z) dz (clamped at the guide). Interpolating κ between gratings
fails where it peaks, between the guide and c2, and that is where (l − z) weighs most. The
estimator uses the mechanics instead: on [0, l0] no distributed load acts, so κ is linear
plus the kink of the measured corrective force, (F/EI)(c2 − z)₊; in the tissue a polynomial
of degree ≤ ``TISSUE_ORDER`` joins it with continuous κ and κ'; κ(l) = 0 at the free tip.
Its few coefficients are fitted to the gratings' κ by least squares, and the tip is linear in
them, so a fixed depth gives a fixed weight vector.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Highest power of (z − l0) in the tissue part of the curvature model.
TISSUE_ORDER = 4
#: Free-length resolution of the cached tip weights (mm).
WEIGHT_QUANTUM_MM = 0.2
#: Weight of the κ(l) = 0 row against a grating row.
_TIP_ROW_WEIGHT = 1e3
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(64)


@dataclass(frozen=True)
class FbgLayout:
    """[fbg]: fibres, gratings and the optics (units in the names)."""

    fibre_radius_mm: float
    fibre_angles_deg: tuple[float, ...]
    grating_positions_from_tip_mm: tuple[float, ...]
    center_wavelengths_nm: FloatArray  # (fibres, gratings)
    photoelastic_coefficient: float = 0.22
    temperature_sensitivity_pm_per_k: float = 10.0

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.fibre_angles_deg), len(self.grating_positions_from_tip_mm)


def wavelengths_nm(
    layout: FbgLayout,
    kappa_x: FloatArray,
    kappa_y: FloatArray,
    axial_strain: float = 0.0,
    delta_t_k: float = 0.0,
) -> FloatArray:
    """Forward model: Bragg wavelengths (fibres × gratings) for curvatures per grating."""
    th = np.radians(np.asarray(layout.fibre_angles_deg))[:, None]
    eps = (
        -layout.fibre_radius_mm * (np.cos(th) * kappa_x[None, :] + np.sin(th) * kappa_y[None, :])
        + axial_strain
    )
    lam0 = layout.center_wavelengths_nm
    shift_t = layout.temperature_sensitivity_pm_per_k * 1e-3 * delta_t_k
    return np.asarray(lam0 * (1.0 + (1.0 - layout.photoelastic_coefficient) * eps) + shift_t)


class CurvatureDecoder:
    """Curvatures (κₓ, κ_y) and the common mode per grating from one frame's wavelengths.

    ``calibration`` (gratings × 2 × fibres), when given, maps the centred strains straight to
    (κₓ, κ_y) per grating (from ``hilctl fbg calibrate`` with frames at known curvatures);
    otherwise the geometric least-squares inverse is used.
    """

    def __init__(self, layout: FbgLayout, calibration: FloatArray | None = None) -> None:
        self.layout = layout
        th = np.radians(np.asarray(layout.fibre_angles_deg))
        r = layout.fibre_radius_mm
        a = np.stack([np.ones_like(th), -r * np.cos(th), -r * np.sin(th)], axis=1)  # (C, 3)
        self._pinv = np.linalg.pinv(a)  # (3, C): [ε̄, κₓ, κ_y]
        self._scale = 1.0 / (layout.center_wavelengths_nm * (1.0 - layout.photoelastic_coefficient))
        self.kx_row = np.ascontiguousarray(self._pinv[1])  # κₓ per unit of each fibre's strain
        self.calibration = calibration

    def strains(self, wavelengths_nm: FloatArray) -> FloatArray:
        """Apparent strains (fibres × gratings, or frames × fibres × gratings)."""
        lam0 = self.layout.center_wavelengths_nm
        return np.asarray((wavelengths_nm - lam0) * self._scale)

    def curvature_x(self, wavelengths_nm: FloatArray) -> FloatArray:
        """κₓ per grating for one frame (fibres × gratings): :meth:`curvatures`' first part,
        without the stacking, for the 1 kHz loop."""
        eps = (wavelengths_nm - self.layout.center_wavelengths_nm) * self._scale
        if self.calibration is None:
            return np.asarray(self._pinv[1] @ eps)
        return self.curvatures(wavelengths_nm)[0]

    def curvatures(self, wavelengths_nm: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(κₓ, κ_y, common-mode strain) per grating, each of shape (…, gratings), in 1/mm."""
        eps = self.strains(wavelengths_nm)
        sol = np.einsum("kc,...cg->...kg", self._pinv, eps)
        kx, ky = sol[..., 1, :], sol[..., 2, :]
        if self.calibration is not None:
            centred = eps - sol[..., :1, :]
            both = np.einsum("gkc,...cg->...kg", self.calibration, centred)
            kx, ky = both[..., 0, :], both[..., 1, :]
        return kx, ky, sol[..., 0, :]


def frame_fault(wavelengths_nm: FloatArray, layout: FbgLayout, band_nm: float) -> str:
    """Why a frame must not be used ("" if it may): NaN, zero or out-of-band wavelengths."""
    wl = np.asarray(wavelengths_nm)
    if wl.shape != layout.shape:
        return f"shape {wl.shape} is not the layout's {layout.shape}"
    if _max_deviation(wl, layout.center_wavelengths_nm) <= band_nm:
        return ""  # the common case in one pass (NaN gives inf and falls through)
    if not np.all(np.isfinite(wl)):
        return "non-finite wavelength"
    if np.any(wl <= 0.0):
        return "zero wavelength"
    if np.any(np.abs(wl - layout.center_wavelengths_nm) > band_nm):
        return "wavelength out of band"
    return ""


def frame_faults(wavelengths_nm: FloatArray, layout: FbgLayout, band_nm: float) -> NDArray[np.str_]:
    """:func:`frame_fault` for a stack of frames (frames × fibres × gratings) at once."""
    wl = np.asarray(wavelengths_nm)
    finite = np.all(np.isfinite(wl), axis=(1, 2))
    zero = np.any(np.nan_to_num(wl, nan=1.0) <= 0.0, axis=(1, 2))
    off = np.any(np.abs(np.nan_to_num(wl - layout.center_wavelengths_nm)) > band_nm, axis=(1, 2))
    out = np.full(wl.shape[0], "", dtype=object)
    out[off] = "wavelength out of band"
    out[zero] = "zero wavelength"
    out[~finite] = "non-finite wavelength"
    return out.astype(str)


@dataclass(frozen=True)
class TipEstimate:
    tip_x_mm: float
    tip_y_mm: float

    @property
    def bending_direction_deg(self) -> float:
        """Direction of the tip's lateral deflection, measured from +x."""
        return math.degrees(math.atan2(self.tip_y_mm, self.tip_x_mm))


#: TipEstimator weights per geometry, then per quantised free length.
_WEIGHTS: dict[tuple[object, ...], dict[int, tuple[NDArray[np.bool_], FloatArray, float]]] = {}


class TipEstimator:
    """The mechanics-informed tip estimator for one needle geometry (see the module doc)."""

    def __init__(
        self,
        layout: FbgLayout,
        flexural_rigidity_n_mm2: float,
        guide_to_tissue_mm: float,
        guide_to_force_mm: float,
    ) -> None:
        self.positions = np.asarray(layout.grating_positions_from_tip_mm, dtype=np.float64)
        self.EI = flexural_rigidity_n_mm2
        self.l0 = guide_to_tissue_mm
        self.c2 = guide_to_force_mm
        # Shared by every estimator of the same geometry: a session's runs (and a daemon's
        # sessions) all walk the same free lengths.
        geometry = (tuple(self.positions.tolist()), self.EI, self.l0, self.c2)
        self._cache = _WEIGHTS.setdefault(geometry, {})
        self._index_cache: dict[int, tuple[NDArray[np.intp], FloatArray, float]] = {}

    def _basis(self, z: FloatArray, order: int) -> FloatArray:
        t = z - self.l0
        cols = [np.ones_like(z), t]
        cols += [np.where(t > 0.0, t, 0.0) ** p for p in range(2, order + 1)]
        return np.stack(cols, axis=-1)

    def _known(self, z: FloatArray) -> FloatArray:
        return np.clip(self.c2 - z, 0.0, None) / self.EI  # κ per newton of corrective force

    def weights(self, free_length_mm: float) -> tuple[NDArray[np.bool_], FloatArray, float]:
        """(mask of gratings in front of the guide, tip weight per grating κ, tip per N of
        corrective force) at free length l: tip = w·κ[mask] + f·F."""
        # Quantised to 0.2 mm (tip effect ≤ ~6 µm: slope 0.05 × 0.1 mm): the weights change
        # smoothly with l, and a control loop asks for a new l every cycle.
        key = round(free_length_mm / WEIGHT_QUANTUM_MM)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        l = key * WEIGHT_QUANTUM_MM
        z = l - self.positions
        mask = z > 0.0
        zs = z[mask]
        order = int(min(TISSUE_ORDER, max(1, zs.size - 1)))
        a = np.vstack([self._basis(zs, order), _TIP_ROW_WEIGHT * self._basis(np.array([l]), order)])
        pinv = np.linalg.pinv(a)  # (p, n + 1)
        zq = 0.5 * l * (_GAUSS_X + 1.0)
        wq = 0.5 * l * _GAUSS_W * (l - zq)
        tip_of_coef = wq @ self._basis(zq, order)  # (p,)
        lever = tip_of_coef @ pinv  # tip per data row
        known_rows = np.concatenate([self._known(zs), _TIP_ROW_WEIGHT * self._known(np.array([l]))])
        # tip = ∫(l−z)(basis·coef + F·known) with coef = pinv (κ − F·known_rows)
        per_force = float(wq @ self._known(zq) - lever @ known_rows)
        out = (mask, np.asarray(lever[: zs.size], dtype=np.float64), per_force)
        if len(self._cache) > 4096:
            self._cache.clear()
        self._cache[key] = out
        return out

    def estimate(
        self,
        free_length_mm: float,
        kappa_x: FloatArray,
        kappa_y: FloatArray,
        corrective_force_n: float,
    ) -> TipEstimate:
        """Tip deflection in x (the force's plane) and y, in mm. κ arrays may carry leading
        frame axes; the result is then per frame via :meth:`estimate_many`."""
        mask, w, per_force = self.weights(free_length_mm)
        tip_x = float(w @ kappa_x[mask] + per_force * corrective_force_n)
        tip_y = float(w @ kappa_y[mask])
        return TipEstimate(tip_x, tip_y)

    def tip_weights(self, free_length_mm: float) -> tuple[NDArray[np.intp], FloatArray, float]:
        """:meth:`weights` with the mask as grating indices, for :func:`checked_tip`."""
        key = round(free_length_mm / WEIGHT_QUANTUM_MM)
        hit = self._index_cache.get(key)
        if hit is None:
            mask, w, per_force = self.weights(free_length_mm)
            hit = self._index_cache[key] = (np.flatnonzero(mask), w, per_force)
        return hit

    def tip_x(self, free_length_mm: float, kappa_x: FloatArray, corrective_force_n: float) -> float:
        """:meth:`estimate`'s tip_x_mm for one frame (the control loop's need)."""
        mask, w, per_force = self.weights(free_length_mm)
        return float(w @ kappa_x[mask]) + per_force * corrective_force_n

    def estimate_many(
        self,
        free_length_mm: float,
        kappa_x: FloatArray,
        kappa_y: FloatArray,
        corrective_force_n: float,
    ) -> tuple[FloatArray, FloatArray]:
        """Vectorised :meth:`estimate` for frames × gratings arrays at one depth and force."""
        mask, w, per_force = self.weights(free_length_mm)
        return (kappa_x[:, mask] @ w + per_force * corrective_force_n, kappa_y[:, mask] @ w)


def checked_tip(
    wavelengths_nm: FloatArray,
    decoder: CurvatureDecoder,
    weights: tuple[NDArray[np.intp], FloatArray, float],
    band_nm: float,
    corrective_force_n: float,
) -> float:
    """The frame check and the tip estimate in one compiled pass over a frame, for the 1 kHz
    loop: :func:`frame_fault` 's band test, then :meth:`CurvatureDecoder.curvature_x` and
    :meth:`TipEstimator.tip_x` with ``weights`` (:meth:`TipEstimator.tip_weights`). NaN when
    the frame is not a control input (a NaN or a wavelength out of band: ask
    :func:`frame_fault` why). Geometric decoding only (no calibration); the frame must have
    the layout's shape."""
    idx, w, per_force = weights
    lam0 = decoder.layout.center_wavelengths_nm
    return float(
        _checked_tip(
            wavelengths_nm, lam0, band_nm, decoder._scale, decoder.kx_row, idx, w, per_force,
            corrective_force_n,
        )
    )  # fmt: skip


@numba.njit(cache=True)
def _checked_tip(
    wl: FloatArray, lam0: FloatArray, band: float, scale: FloatArray, pinv_kx: FloatArray,
    idx: NDArray[np.intp], w: FloatArray, per_force: float, force: float,
) -> float:  # fmt: skip
    if not _max_deviation(wl, lam0) <= band:
        return np.nan
    tip = per_force * force
    for k in range(idx.size):
        g = idx[k]
        kx = 0.0
        for c in range(wl.shape[0]):
            kx += pinv_kx[c] * ((wl[c, g] - lam0[c, g]) * scale[c, g])
        tip += w[k] * kx
    return tip


@numba.njit(cache=True)
def _max_deviation(wl: FloatArray, lam0: FloatArray) -> float:
    """max |λ − λ₀| over a frame; inf if any λ is NaN."""
    worst = 0.0
    for i in range(wl.shape[0]):
        for j in range(wl.shape[1]):
            d = abs(wl[i, j] - lam0[i, j])
            if not d <= worst:
                worst = d if d == d else np.inf
    return worst
