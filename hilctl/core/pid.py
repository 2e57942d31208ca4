"""Force controllers: the interface, the registry, the PID baselines (spec §1 step 4).

A controller turns the force reference y_d and the measured force y (N) into the drive
command u (pusher position setpoint, mm), once per cycle. Output and rate limits are applied
by every controller, and the stored u is the limited one (anti-windup for velocity forms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class CommandLimits:
    """|u| ≤ limit_mm and |Δu| ≤ rate_mm_s·dt."""

    limit_mm: float = 10.0
    rate_mm_s: float = 50.0
    dt_s: float = 0.001

    def apply(self, u_mm: float, u_prev_mm: float) -> float:
        if not math.isfinite(u_mm):
            return u_prev_mm
        step = self.rate_mm_s * self.dt_s
        u = min(max(u_mm, u_prev_mm - step), u_prev_mm + step)
        return min(max(u, -self.limit_mm), self.limit_mm)


class ForceController(Protocol):
    """What the control loop needs of a force controller."""

    name: str

    def reset(self) -> None:
        """Forget all state; the next update starts from u = 0."""

    def update(self, reference_n: float, measured_n: float) -> float:
        """One cycle: the drive command (mm) for this reference and measurement."""


@dataclass(frozen=True)
class Fopdt:
    """First-order plus dead time model of command → measured force: k e^{−θs}/(τs + 1)."""

    gain_n_per_mm: float
    time_constant_s: float
    dead_time_s: float


@dataclass(frozen=True)
class PidGains:
    """Velocity-form I-PD gains per cycle: Δu = K_I e − K_P Δy − K_D Δ²y (mm/N)."""

    k_i: float
    k_p: float
    k_d: float


def simc_gains(model: Fopdt, dt_s: float, tau_c_s: float | None = None) -> PidGains:
    """SIMC PI tuning (Skogestad 2003) of a FOPDT model, in the velocity I-P form.

    K_c = τ / (k (τ_c + θ)), τ_I = min(τ, 4(τ_c + θ)), with the "tight" choice τ_c = θ
    unless given. In velocity form K_P = K_c and K_I = K_c·dt/τ_I; SIMC gives no derivative
    action for a first-order process, so K_D = 0.
    """
    tau_c = model.dead_time_s if tau_c_s is None else tau_c_s
    kc = model.time_constant_s / (model.gain_n_per_mm * (tau_c + model.dead_time_s))
    tau_i = min(model.time_constant_s, 4.0 * (tau_c + model.dead_time_s))
    return PidGains(k_i=kc * dt_s / tau_i, k_p=kc, k_d=0.0)


class NoCorrection:
    """``none``: no corrective force at all (u = 0)."""

    name = "none"

    def reset(self) -> None:
        pass

    def update(self, reference_n: float, measured_n: float) -> float:
        return 0.0


class Feedforward:
    """Open loop: u = y_d / k, the nominal static gain inverted, no feedback."""

    name = "feedforward"

    def __init__(self, gain_n_per_mm: float, limits: CommandLimits) -> None:
        self.gain = gain_n_per_mm
        self.limits = limits
        self.u = 0.0

    def reset(self) -> None:
        self.u = 0.0

    def update(self, reference_n: float, measured_n: float) -> float:
        self.u = self.limits.apply(reference_n / self.gain, self.u)
        return self.u


class _FixedGainPid:
    """Shared construction of the fixed-gain PIDs."""

    def __init__(self, gains: PidGains, limits: CommandLimits) -> None:
        self.gains = gains
        self.limits = limits
        self.reset()

    def reset(self) -> None:
        raise NotImplementedError


class VelocityPid(_FixedGainPid):
    """``pid``: the paper's velocity (I-PD) form with fixed gains (Eq 22)."""

    name = "pid"

    def reset(self) -> None:
        self.u = 0.0
        self.y1: float | None = None
        self.y2: float | None = None

    def update(self, reference_n: float, measured_n: float) -> float:
        y = measured_n
        y1 = y if self.y1 is None else self.y1
        y2 = y1 if self.y2 is None else self.y2
        g = self.gains
        du = g.k_i * (reference_n - y) - g.k_p * (y - y1) - g.k_d * (y - 2 * y1 + y2)
        self.u = self.limits.apply(self.u + du, self.u)  # stored saturated: anti-windup
        self.y2, self.y1 = y1, y
        return self.u


class PositionalPid(_FixedGainPid):
    """``pid-positional``: u = K_c e + I − K_c T_d dy/dt, derivative on measurement, with
    conditional-integration anti-windup (the integral is frozen while u is limited)."""

    name = "pid-positional"

    def reset(self) -> None:
        self.u = 0.0
        self.integral = 0.0
        self.y1: float | None = None

    def update(self, reference_n: float, measured_n: float) -> float:
        g = self.gains
        e = reference_n - measured_n
        y1 = measured_n if self.y1 is None else self.y1
        trial_integral = self.integral + g.k_i * e
        raw = g.k_p * e + trial_integral - g.k_d * (measured_n - y1)
        u = self.limits.apply(raw, self.u)
        if u == raw:
            self.integral = trial_integral
        self.u = u
        self.y1 = measured_n
        return u
