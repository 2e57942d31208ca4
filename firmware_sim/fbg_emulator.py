"""The simulated FBG interrogator, numerical part (spec §3, §4). No I/O.

From the true curvature at each grating, :class:`FbgEmulator` makes the wavelengths a real
interrogator would report, with white noise (pm RMS), a common-mode temperature drift
(default 15 K over the first minute: body against room temperature, ~150 pm) and, when
configured, dropped, late, corrupt and NaN frames. :mod:`firmware_sim.demodulator` puts them
on a pty or a Hyperion TCP stream.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from firmware_sim.draws import Draws
from hilctl.core.fbg import FbgLayout
from hilctl.core.frames import WavelengthFrame, encode_serial


@dataclass(frozen=True)
class EmulatorParams:
    """How the emulated interrogator misbehaves (all off except noise and drift)."""

    noise_pm: float = 1.0
    drift_k: float = 15.0
    drift_duration_s: float = 60.0  # linear ramp to drift_k; 0 = a step at t = 0
    axial_strain: float = 0.0
    drop_rate: float = 0.0
    late_rate: float = 0.0
    late_frames: int = 3  # a late frame arrives this many frames later
    corrupt_rate: float = 0.0
    nan_rate: float = 0.0


class FbgEmulator:
    """Wavelength frames from true curvatures. Deterministic for a seed."""

    def __init__(self, layout: FbgLayout, params: EmulatorParams, seed: int = 0) -> None:
        self.layout = layout
        self.params = params
        self.rng = np.random.default_rng(seed)
        self.sequence = 0
        self._late: list[tuple[int, WavelengthFrame]] = []
        #: Added to the drift (K): a temperature step injected by firmware_sim's [faults].
        self.temperature_offset_k = 0.0
        # wavelengths_nm's forward model with its constants taken out of the 1 kHz path:
        # λ = λ₀ + λ₀(1 − p_e)·ε + S_T·ΔT, ε = −r(cos θ κₓ + sin θ κ_y) + ε_axial.
        th = np.radians(np.asarray(layout.fibre_angles_deg, dtype=np.float64))[:, None]
        self._cx = -layout.fibre_radius_mm * np.cos(th)
        self._cy = -layout.fibre_radius_mm * np.sin(th)
        self._lam0 = np.asarray(layout.center_wavelengths_nm, dtype=np.float64)
        self._gain = self._lam0 * (1.0 - layout.photoelastic_coefficient)
        self._nm_per_k = layout.temperature_sensitivity_pm_per_k * 1e-3
        self._cx, self._cy = self._cx.ravel(), self._cy.ravel()
        self._noise = Draws(self.rng, "normal", self._lam0.shape)
        self._uniform = Draws(self.rng, "uniform")
        zero = np.zeros(self._lam0.shape[1])  # load the kernel now, not on the first tick
        _wavelengths(
            self._cx, self._cy, self._lam0, self._gain, zero, zero, 0.0, 0.0,
            np.empty(self._lam0.shape),
        )  # fmt: skip

    def temperature_k(self, t_s: float) -> float:
        p = self.params
        if p.drift_duration_s <= 0:
            return p.drift_k
        return p.drift_k * min(max(t_s / p.drift_duration_s, 0.0), 1.0)

    def frames(self, t_s: float, kappa_x: np.ndarray, kappa_y: np.ndarray) -> list[WavelengthFrame]:
        """The frames the interrogator emits at ``t_s``: usually one, none when this one is
        dropped or held back, two when a late one is released with it."""
        p = self.params
        self.sequence += 1
        wl: np.ndarray = np.empty(self._lam0.shape)
        _wavelengths(
            self._cx, self._cy, self._lam0, self._gain, kappa_x, kappa_y,
            p.axial_strain, self._nm_per_k * (self.temperature_k(t_s) + self.temperature_offset_k),
            wl,
        )  # fmt: skip
        if p.noise_pm:
            wl += (p.noise_pm * 1e-3) * self._noise.array()
        if p.nan_rate and self.rng.random() < p.nan_rate:
            fibres, gratings = self._lam0.shape
            wl[self.rng.integers(fibres), self.rng.integers(gratings)] = np.nan
        frame = WavelengthFrame(self.sequence, round(t_s * 1e9), wl)
        out: list[WavelengthFrame] = []
        if self._late:
            out = [f for due, f in self._late if due <= self.sequence]
            self._late = [(due, f) for due, f in self._late if due > self.sequence]
        u = self._uniform.scalar()
        if u < p.drop_rate:
            return out
        if u < p.drop_rate + p.late_rate:
            self._late.append((self.sequence + p.late_frames, frame))
            return out
        return [*out, frame]

    def encode(self, frame: WavelengthFrame) -> bytes:
        """The serial bytes of ``frame``, with one byte flipped at ``corrupt_rate``."""
        data = encode_serial(frame)
        if self.params.corrupt_rate and self.rng.random() < self.params.corrupt_rate:
            b = bytearray(data)
            i = int(self.rng.integers(4, len(b)))
            b[i] ^= 0xFF
            data = bytes(b)
        return data


@numba.njit(cache=True)
def _wavelengths(
    cx: np.ndarray, cy: np.ndarray, lam0: np.ndarray, gain: np.ndarray, kappa_x: np.ndarray,
    kappa_y: np.ndarray, axial: float, shift_nm: float, out: np.ndarray,
) -> None:  # fmt: skip
    """λ = λ₀ + λ₀(1 − p_e)(−r(cos θ κₓ + sin θ κ_y) + ε_axial) + S_T ΔT, fibres × gratings."""
    for f in range(lam0.shape[0]):
        for g in range(lam0.shape[1]):
            eps = cx[f] * kappa_x[g] + cy[f] * kappa_y[g] + axial
            out[f, g] = lam0[f, g] + gain[f, g] * eps + shift_nm
