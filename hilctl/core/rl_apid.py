"""RL-APID: the actor-critic adaptive PID of the paper (Eq 22–46, Algorithm 1).

Control law, velocity form (Eq 22–23)::

    Δu(t) = K_I e(t) − K_P Δy(t) − K_D Δ²y(t) = K(t)·Θ(t),   Θ = [e, −Δy, −Δ²y]

so Θ's components pair with (K_I, K_P, K_D) in that order. One RBF hidden layer
φ_j = exp(−‖x − μ_j‖² / 2σ_j²) on the normalised state x = Θ / scale feeds the actor,
K_g = Σ_j w_gj φ_j (g ∈ I, P, D), and the critic V = Σ_j v_j φ_j. The reward is a cost,
r(t) = ½ (y_d(t+1) − y(t+1))² (Eq 34); the TD error δ = r + γ V(t+1) − V(t) (Eq 35); every
weight descends J = ½ δ² (Eq 36). The discount is given as a horizon, γ = e^(−dt/horizon)
(``horizon_ms``, at least the drive's lag: the paper gives no γ).

Derivation of the updates (the critic's is a semi-gradient: V(t+1) is its target, held fixed):

* Critic (Eq 46): ∂J/∂v_j = δ · ∂δ/∂v_j = −δ φ_j(t), so v_j += α_v δ φ_j(t).
* Actor (Eq 37–40): δ depends on w through y(t+1) = y(u(t)), in the reward and in V(t+1):
  ∂J/∂w_gj = δ · ∂δ/∂y(t+1) · ∂y(t+1)/∂u(t) · ∂u(t)/∂K_g · ∂K_g/∂w_gj,
  ∂δ/∂y(t+1) = −e(t+1) + γ ∂V(t+1)/∂y(t+1),
  where ∂u/∂K_g = Θ_g(t), the gain's *own* component of Θ (the paper's Eq 38–40 mix the
  components' signs), J_p = ∂y(t+1)/∂u(t) = |J_p| sign(J_p) with |J_p| absorbed into α_w
  (Eq 41–43), and V(t+1) = Σ v_j φ_j(x(t+1)) sees y(t+1) in all three components of
  x(t+1): ∂x_i/∂y(t+1) = −1/scale_i. Hence
  w_gj += α_w δ (e(t+1) + γ Σ_i ∂V/∂x_i · scale_e/scale_i) sign(J_p) Θ_g(t) φ_j(t).
  ``actor_gradient = "semi"`` drops the V(t+1) term (a semi-gradient in the actor too).
* Centres and widths (Eq 44–45) enter J through V(t): ∂φ_j/∂μ_ij = φ_j (x_i − μ_ij)/σ_j² and
  ∂φ_j/∂σ_j = φ_j ‖x − μ_j‖²/σ_j³, so μ_ij += α_μ δ v_j φ_j (x_i − μ_ij)/σ_j² and
  σ_j += α_σ δ v_j φ_j ‖x − μ_j‖²/σ_j³ (v_j before its own update).

Normalisation (not in the paper, whose rates fit its own units): the learning sees only
normalised signals. The state is x = Θ / scale (per component), the reward is
r = ½ ẽ(t+1)² with ẽ = x₀ = e / error_scale, and the actor's outputs are dimensionless gain
multipliers, K_g = unit_g · k̃_g with unit = (K_I⁰, K_P⁰, K_P⁰/10) from the PID baseline.
The rules above then hold with Θ_g → x_g and e → ẽ, and J_p is the sign of the plant in
these coordinates. With raw units, α_w = 0.13 moved K_I (0.055 mm/N) by ~1 per cycle.
The scales of Δy and Δ²y are set against the load cell's noise, not the signal: at a scale
near the noise, noise alone moves Σφ(x)/Σφ(0) by tens of per cent every cycle and the gains
follow the noise; at 5 × the noise of Δ²y they move by ~2 %.

Guard rails (not in the paper): multipliers clipped to [gain_min_factor, gain_max_factor] for
K_I and K_P and [0, gain_max_factor] for K_D, and the update of a gain that is at a bound and
would leave it is dropped (projection). The floor is there because K = Σ w φ vanishes when the
state leaves the RBF coverage (a large error, shrunk widths): in a 100 000-cycle test without
it all three gains reached 0 and stayed there, the command frozen, the error at 4 N.
Widths are clamped to [σ_min, σ_max]; the command is limited in size and rate and stored
limited (anti-windup); a non-finite measurement leaves the command and the learning as they
are. ``tests/unit/test_controllers.py`` checks each update against a finite-difference
gradient of J.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from hilctl.core.pid import CommandLimits, PidGains

FloatArray = NDArray[np.float64]

# Index of each value in the packed configuration vector the kernel reads.
_ALPHA_W, _ALPHA_V, _ALPHA_MU, _ALPHA_SIGMA, _GAMMA, _SIGN = range(6)
_SIGMA_MIN, _SIGMA_MAX, _U_LIMIT, _DU_LIMIT = range(6, 10)
_SCALE = slice(10, 13)
_UNIT = slice(13, 16)
_FACTOR = 16
_FLOOR = slice(17, 20)
_PAPER_GRADIENT = 20
# Packed memory: has_prev, y(t−1), y(t−2), u(t−1), V(t−1), last δ.
_HAS, _Y1, _Y2, _U, _VPREV, _DELTA = range(6)


@dataclass(frozen=True)
class RlApidParams:
    """RL-APID settings ([rl_apid]); defaults are the issue's α, the paper's h = 5 and its
    chain rule."""

    nodes: int = 5
    alpha_w: float = 0.13
    alpha_v: float = 0.35
    alpha_mu: float = 0.027
    alpha_sigma: float = 0.015
    horizon_ms: float = 20.0
    jacobian_sign: float = 1.0
    sigma_min: float = 0.2
    sigma_max: float = 5.0
    sigma_init: float = 1.0
    error_scale_n: float = 1.0
    rate_scale_n: float = 0.25
    accel_scale_n: float = 0.25
    gain_max_factor: float = 2.0
    gain_min_factor: float = 0.25
    actor_gradient: str = "paper"

    def gamma(self, dt_s: float) -> float:
        """The discount per cycle of the horizon: γ = e^(−dt/horizon)."""
        return math.exp(-dt_s / (self.horizon_ms / 1000.0))


class RlApid:
    """``rl-apid``: the adaptive controller. Gains start at the PID baseline's."""

    name = "rl-apid"

    def __init__(self, params: RlApidParams, initial: PidGains, limits: CommandLimits) -> None:
        if params.jacobian_sign not in (-1.0, 1.0):
            raise ValueError("jacobian_sign must be +1 or -1")
        if params.actor_gradient not in ("semi", "paper"):
            raise ValueError("actor_gradient must be 'semi' or 'paper'")
        self.params = params
        self.initial = initial
        self.limits = limits
        h = params.nodes
        # The network learns dimensionless gain multipliers: K_g = unit_g · k̃_g with
        # k̃ ∈ [0, gain_max_factor]. Units: the baseline K_I, K_P and, for K_D (0 in the SIMC
        # baseline), a tenth of K_P: Δ²y is the noisiest input and feeds the command directly.
        unit = np.array([initial.k_i, initial.k_p, max(initial.k_d, 0.1 * initial.k_p)])
        self._m0 = np.array([1.0, 1.0, initial.k_d / unit[2]])
        self.cfg = np.array(
            [params.alpha_w, params.alpha_v, params.alpha_mu, params.alpha_sigma,
             params.gamma(limits.dt_s), params.jacobian_sign, params.sigma_min,
             params.sigma_max, limits.limit_mm, limits.rate_mm_s * limits.dt_s,
             params.error_scale_n, params.rate_scale_n, params.accel_scale_n, *unit,
             params.gain_max_factor, params.gain_min_factor, params.gain_min_factor, 0.0,
             1.0 if params.actor_gradient == "paper" else 0.0],
            dtype=np.float64,
        )  # fmt: skip
        self.gain_max = unit * params.gain_max_factor
        # The learner's state: views into one array, so that a cycle hands the compiled
        # step one array, not nine (each array argument adds to the call's cost).
        self._state = np.zeros(_state_size(h))
        (
            self.w, self.v, self.mu, self.sigma, self.mem, self.x_prev, self.theta_prev,
            self.phi_prev, self.gains,
        ) = _state_views(self._state, h)  # fmt: skip
        self.reset()

    def reset(self) -> None:
        p = self.params
        h = p.nodes
        self.mu[:] = 0.0
        self.mu[0] = np.linspace(-1.0, 1.0, h) if h > 1 else 0.0
        self.sigma[:] = p.sigma_init
        phi0 = np.exp(-np.sum(self.mu**2, axis=0) / (2 * self.sigma**2))
        self.w[:] = (self._m0 / phi0.sum())[:, None]  # K(x = 0) = the baseline gains
        self.v[:] = 0.0
        self.mem[:] = 0.0
        self.gains[:] = self._m0 * self.cfg[_UNIT]

    @property
    def u(self) -> float:
        return float(self.mem[_U])

    @property
    def td_error(self) -> float:
        return float(self.mem[_DELTA])

    def update(self, reference_n: float, measured_n: float) -> float:
        if not (math.isfinite(reference_n) and math.isfinite(measured_n)):
            return float(self.mem[_U])
        return float(_update(self.cfg, self._state, self.params.nodes, reference_n, measured_n))


def _state_size(h: int) -> int:
    """w (3·h), v (h), μ (3·h), σ (h), mem (6), x_prev (3), θ_prev (3), φ_prev (h), gains (3)."""
    return 9 * h + 15


@njit(cache=True)
def _state_views(state: FloatArray, h: int) -> tuple[FloatArray, ...]:
    """The learner's arrays as views into ``state`` (:func:`_state_size`), in that order."""
    w = state[0 : 3 * h].reshape((3, h))
    v = state[3 * h : 4 * h]
    mu = state[4 * h : 7 * h].reshape((3, h))
    sigma = state[7 * h : 8 * h]
    mem = state[8 * h : 8 * h + 6]
    x_prev = state[8 * h + 6 : 8 * h + 9]
    theta_prev = state[8 * h + 9 : 8 * h + 12]
    phi_prev = state[8 * h + 12 : 9 * h + 12]
    gains = state[9 * h + 12 : 9 * h + 15]
    return w, v, mu, sigma, mem, x_prev, theta_prev, phi_prev, gains


@njit(cache=True)
def _update(cfg: FloatArray, state: FloatArray, h: int, ref: float, y: float) -> float:
    """One :func:`_step` on the state's views."""
    w, v, mu, sigma, mem, x_prev, theta_prev, phi_prev, gains = _state_views(state, h)
    return _step(cfg, w, v, mu, sigma, mem, x_prev, theta_prev, phi_prev, gains, ref, y)


@njit(cache=True)
def _rbf(x: FloatArray, mu: FloatArray, sigma: FloatArray, out: FloatArray) -> None:
    for j in range(sigma.size):
        d2 = 0.0
        for i in range(3):
            d = x[i] - mu[i, j]
            d2 += d * d
        out[j] = math.exp(-d2 / (2.0 * sigma[j] * sigma[j]))


@njit(cache=True)
def _step(
    cfg: FloatArray, w: FloatArray, v: FloatArray, mu: FloatArray, sigma: FloatArray,
    mem: FloatArray, x_prev: FloatArray, theta_prev: FloatArray, phi_prev: FloatArray,
    gains: FloatArray, ref: float, y: float,
) -> float:  # fmt: skip
    h = v.size
    has_prev = mem[_HAS] > 0.5
    y1 = mem[_Y1] if has_prev else y
    y2 = mem[_Y2] if has_prev else y
    e = ref - y
    theta = np.empty(3)
    theta[0] = e
    theta[1] = -(y - y1)
    theta[2] = -(y - 2.0 * y1 + y2)
    x = np.empty(3)
    for i in range(3):
        x[i] = theta[i] / cfg[10 + i]
    phi = np.empty(h)
    if has_prev:
        # TD error of the previous action: r = ½ e(t+1)², V(t+1) with the current weights.
        _rbf(x, mu, sigma, phi)
        v_now = 0.0
        for j in range(h):
            v_now += v[j] * phi[j]
        delta = 0.5 * x[0] * x[0] + cfg[_GAMMA] * v_now - mem[_VPREV]
        mem[_DELTA] = delta
        # ∂δ/∂y(t+1) in the error's units, up to the factor −1/error_scale that α_w absorbs:
        # ẽ(t+1) from the reward, and with the paper's chain rule also γ ∂V(t+1)/∂y(t+1),
        # V(t+1) through all three components of x(t+1) (each −1/scale_i in y(t+1)).
        dd = x[0]
        if cfg[_PAPER_GRADIENT] > 0.5:
            dv = 0.0
            for j in range(h):
                s2 = sigma[j] * sigma[j]
                for i in range(3):
                    dv -= v[j] * phi[j] * (x[i] - mu[i, j]) / s2 * (cfg[10] / cfg[10 + i])
            dd += cfg[_GAMMA] * dv
        # Actor, with projection onto [0, gain_max_factor].
        for g in range(3):
            k_prev = 0.0
            for j in range(h):
                k_prev += w[g, j] * phi_prev[j]
            step = cfg[_ALPHA_W] * delta * dd * cfg[_SIGN] * x_prev[g]
            if (k_prev >= cfg[_FACTOR] and step > 0.0) or (k_prev <= cfg[17 + g] and step < 0.0):
                continue
            for j in range(h):
                w[g, j] += step * phi_prev[j]
        # Centres and widths (with v before its update), then the critic.
        for j in range(h):
            coef = delta * v[j] * phi_prev[j]
            s2 = sigma[j] * sigma[j]
            d2 = 0.0
            for i in range(3):
                d = x_prev[i] - mu[i, j]
                d2 += d * d
                mu[i, j] += cfg[_ALPHA_MU] * coef * d / s2
            s_new = sigma[j] + cfg[_ALPHA_SIGMA] * coef * d2 / (s2 * sigma[j])
            sigma[j] = min(max(s_new, cfg[_SIGMA_MIN]), cfg[_SIGMA_MAX])
        for j in range(h):
            v[j] += cfg[_ALPHA_V] * delta * phi_prev[j]
    # The action at t with the updated network (Algorithm 1, steps 5–8).
    _rbf(x, mu, sigma, phi)
    du = 0.0
    v_t = 0.0
    for g in range(3):
        k = 0.0
        for j in range(h):
            k += w[g, j] * phi[j]
        k = min(max(k, cfg[17 + g]), cfg[_FACTOR]) * cfg[13 + g]
        gains[g] = k
        du += k * theta[g]
    for j in range(h):
        v_t += v[j] * phi[j]
    u_prev = mem[_U]
    u = min(max(u_prev + du, u_prev - cfg[_DU_LIMIT]), u_prev + cfg[_DU_LIMIT])
    u = min(max(u, -cfg[_U_LIMIT]), cfg[_U_LIMIT])
    mem[_HAS] = 1.0
    mem[_Y2] = y1
    mem[_Y1] = y
    mem[_U] = u
    mem[_VPREV] = v_t
    for i in range(3):
        x_prev[i] = x[i]
        theta_prev[i] = theta[i]
    for j in range(h):
        phi_prev[j] = phi[j]
    return u
