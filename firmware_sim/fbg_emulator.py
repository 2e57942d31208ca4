"""The simulated FBG interrogator, numerical part (spec §3, §4). No I/O.

From the true curvature at each grating, :class:`FbgEmulator` makes the wavelengths a real
interrogator would report, with white noise (pm RMS), a common-mode temperature drift
(default 15 K over the first minute: body against room temperature, ~150 pm) and, when
configured, dropped, late, corrupt and NaN frames. :mod:`firmware_sim.demodulator` puts them
on a pty or a Hyperion TCP stream.

A needle as built is not the nominal layout (:class:`NeedleFbg`, drawn per needle): its
gratings sit ``position_sd_mm`` off, its fibres ``angle_sd_deg`` off, each grating's strain
gain is off by ``gain_sd`` (relative), and in tissue its fibres differ in temperature by up
to ``temperature_gradient_k`` (a gradient across the needle, which a three-fibre decoder
cannot tell from bending). Axial strain (the friction along the inserted length) is a
common mode per grating.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba
import numpy as np

from firmware_sim.draws import Draws
from hilctl.core.fbg import FbgLayout
from hilctl.core.frames import WavelengthFrame, encode_serial


@dataclass(frozen=True)
class FbgErrors:
    """How far a needle as built is from its nominal layout (standard deviations)."""

    position_sd_mm: float = 0.0
    angle_sd_deg: float = 0.0
    gain_sd: float = 0.0
    temperature_gradient_k: float = 0.0

    @property
    def any(self) -> bool:
        return bool(
            self.position_sd_mm or self.angle_sd_deg or self.gain_sd or self.temperature_gradient_k
        )


@dataclass(frozen=True)
class NeedleFbg:
    """One needle's FBG truth: grating positions from the tip (mm), fibre angles (deg), the
    strain gain of each grating (fibres × gratings, 1 = nominal) and each fibre's share of
    the temperature gradient (K, max − min = the gradient)."""

    positions_from_tip_mm: np.ndarray
    angles_deg: np.ndarray
    gain: np.ndarray
    fibre_temperature_k: np.ndarray

    @functools.cached_property
    def has_gradient(self) -> bool:
        """Whether any fibre is off the mean temperature (asked every tick)."""
        return bool(self.fibre_temperature_k.any())

    @classmethod
    def nominal(cls, layout: FbgLayout) -> NeedleFbg:
        fibres, gratings = layout.shape
        return cls(
            np.asarray(layout.grating_positions_from_tip_mm, dtype=np.float64),
            np.asarray(layout.fibre_angles_deg, dtype=np.float64),
            np.ones((fibres, gratings)),
            np.zeros(fibres),
        )

    @classmethod
    def draw(cls, layout: FbgLayout, errors: FbgErrors, seed: int) -> NeedleFbg:
        """A needle as built, reproducible from ``seed`` (its own stream: the plant's other
        draws are the same with or without errors)."""
        nominal = cls.nominal(layout)
        if not errors.any:
            return nominal
        rng = np.random.default_rng([seed, 0xFB6])
        pos = (
            nominal.positions_from_tip_mm
            + rng.normal(0.0, 1.0, nominal.positions_from_tip_mm.size) * errors.position_sd_mm
        )
        ang = (
            nominal.angles_deg + rng.normal(0.0, 1.0, nominal.angles_deg.size) * errors.angle_sd_deg
        )
        gain = 1.0 + rng.normal(0.0, 1.0, nominal.gain.shape) * errors.gain_sd
        direction = rng.uniform(0.0, 2.0 * np.pi)
        share = np.cos(np.radians(nominal.angles_deg) - direction)
        span = float(share.max() - share.min()) or 1.0
        temp = errors.temperature_gradient_k * (share - share.mean()) / span
        return cls(np.sort(pos), ang, gain, temp)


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

    def __init__(
        self,
        layout: FbgLayout,
        params: EmulatorParams,
        seed: int = 0,
        needle: NeedleFbg | None = None,
    ) -> None:
        self.layout = layout
        self.params = params
        self.needle = needle or NeedleFbg.nominal(layout)
        self.rng = np.random.default_rng(seed)
        self.sequence = 0
        self._late: list[tuple[int, WavelengthFrame]] = []
        #: Added to the drift (K): a temperature step injected by firmware_sim's [faults].
        self.temperature_offset_k = 0.0
        # wavelengths_nm's forward model with its constants taken out of the 1 kHz path:
        # λ = λ₀ + λ₀(1 − p_e)·ε + S_T·ΔT, ε = −r(cos θ κₓ + sin θ κ_y) + ε_axial.
        th = np.radians(self.needle.angles_deg)[:, None]
        self._cx = -layout.fibre_radius_mm * np.cos(th)
        self._cy = -layout.fibre_radius_mm * np.sin(th)
        self._lam0 = np.asarray(layout.center_wavelengths_nm, dtype=np.float64)
        self._gain = self._lam0 * (1.0 - layout.photoelastic_coefficient) * self.needle.gain
        self._nm_per_k = layout.temperature_sensitivity_pm_per_k * 1e-3
        self._cx, self._cy = self._cx.ravel(), self._cy.ravel()
        self._noise = Draws(self.rng, "normal", self._lam0.shape)
        self._uniform = Draws(self.rng, "uniform")
        self._axial = np.full(self._lam0.shape[1], params.axial_strain)
        self._fibre_shift = np.zeros(self._lam0.shape[0])
        self._no_noise = np.zeros(self._lam0.shape)
        zero = np.zeros(self._lam0.shape[1])  # load the kernel now, not on the first tick
        _wavelengths(
            self._cx, self._cy, self._lam0, self._gain, zero, zero, zero, 0.0,
            self._fibre_shift, self._no_noise, 0.0, np.empty(self._lam0.shape),
        )  # fmt: skip

    def _ramp(self, t_s: float) -> float:
        """How far the needle has warmed to the body: 0 at the start, 1 after the drift."""
        p = self.params
        if p.drift_duration_s <= 0:
            return 1.0
        return min(max(t_s / p.drift_duration_s, 0.0), 1.0)

    def temperature_k(self, t_s: float) -> float:
        return self.params.drift_k * self._ramp(t_s)

    def frames(
        self,
        t_s: float,
        kappa_x: np.ndarray,
        kappa_y: np.ndarray,
        axial_strain: np.ndarray | None = None,
    ) -> list[WavelengthFrame]:
        """The frames the interrogator emits at ``t_s``: usually one, none when this one is
        dropped or held back, two when a late one is released with it. ``axial_strain`` per
        grating (default: the params' one value)."""
        p = self.params
        self.sequence += 1
        wl: np.ndarray = np.empty(self._lam0.shape)
        if axial_strain is None:
            if self._axial[0] != p.axial_strain:  # the params replaced (a test's fault)
                self._axial = np.full(self._axial.size, p.axial_strain)
            axial_strain = self._axial
        ramp = self._ramp(t_s)
        if self.needle.has_gradient:
            np.multiply(
                self.needle.fibre_temperature_k, self._nm_per_k * ramp, out=self._fibre_shift
            )
        _wavelengths(
            self._cx, self._cy, self._lam0, self._gain, kappa_x, kappa_y,
            axial_strain,
            self._nm_per_k * (p.drift_k * ramp + self.temperature_offset_k),  # temperature_k
            self._fibre_shift, self._noise.array() if p.noise_pm else self._no_noise,
            p.noise_pm * 1e-3, wl,
        )  # fmt: skip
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
        return [*out, frame] if out else [frame]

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
    kappa_y: np.ndarray, axial: np.ndarray, shift_nm: float, fibre_shift_nm: np.ndarray,
    noise: np.ndarray, noise_nm: float, out: np.ndarray,
) -> None:  # fmt: skip
    """λ = λ₀ + λ₀(1 − p_e)·γ·(−r(cos θ κₓ + sin θ κ_y) + ε_axial) + S_T (ΔT + ΔT_fibre)
    + σ·n, fibres × gratings (γ: the grating's strain gain, 1 nominal; n: standard normal
    draws, σ the noise in nm)."""
    for f in range(lam0.shape[0]):
        for g in range(lam0.shape[1]):
            eps = cx[f] * kappa_x[g] + cy[f] * kappa_y[g] + axial[g]
            out[f, g] = lam0[f, g] + gain[f, g] * eps + shift_nm + fibre_shift_nm[f]
            if noise_nm:
                out[f, g] += noise_nm * noise[f, g]
