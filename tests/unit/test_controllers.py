"""Force controllers, the drive plant and the metrics (issue: controllers)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.drive import DriveParams, LinearDrive
from hilctl.config import HilctlConfig
from hilctl.control.controllers import (
    command_limits,
    make_controller,
    needle_compliance_at_c2_mm_per_n,
    nominal_drive_model,
)
from hilctl.core.metrics import run_metrics
from hilctl.core.pid import CommandLimits, Fopdt, PidGains, VelocityPid, simc_gains
from hilctl.core.rl_apid import RlApid, RlApidParams
from hilctl.errors import ConfigError

CFG = HilctlConfig()
LIMITS = command_limits(CFG)
GAINS = simc_gains(nominal_drive_model(CFG), 0.001)


def _warm_controller(seed: int = 0, params: RlApidParams | None = None) -> RlApid:
    """An RL-APID after a few hundred cycles on the drive, gains strictly inside the box."""
    ctl = RlApid(params or RlApidParams(), GAINS, LIMITS)
    drive = LinearDrive(DriveParams(), seed=seed)
    c = needle_compliance_at_c2_mm_per_n(CFG)
    y = 0.0
    for k in range(300):
        y = drive.tick(ctl.update(-2.0 if k > 20 else 0.0, y), needle_compliance_mm_per_n=c)
    return ctl


def _rbf(x: np.ndarray, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    return np.exp(-np.sum((x[:, None] - mu) ** 2, axis=0) / (2 * sigma**2))


def _fd_grad(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:  # type: ignore[no-untyped-def]
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        g[idx] = (f(xp) - f(xm)) / (2 * h)
    return g


# A warm-up seed each whose multipliers end strictly inside the box: at its edges the
# projection drops the step, and the gradient is not the update's.
@pytest.mark.parametrize(("gradient", "seed"), [("paper", 1), ("semi", 0)])
def test_every_update_rule_is_gradient_descent_on_half_delta_squared(
    gradient: str, seed: int
) -> None:
    ctl = _warm_controller(seed, RlApidParams(actor_gradient=gradient))
    p = ctl.params
    snap = {
        k: getattr(ctl, k).copy()
        for k in ("w", "v", "mu", "sigma", "mem", "x_prev", "theta_prev", "phi_prev")
    }
    ref, y_next = -2.0, float(ctl.mem[1]) - 0.03  # a measurement that leaves an error
    # Quantities at t+1 from the snapshot (what the kernel computes before updating).
    y1, y2 = snap["mem"][1], snap["mem"][2]
    e1 = ref - y_next
    theta1 = np.array([e1, -(y_next - y1), -(y_next - 2 * y1 + y2)])
    scales = np.array([p.error_scale_n, p.rate_scale_n, p.accel_scale_n])
    x1 = theta1 / scales
    v1 = snap["v"] @ _rbf(x1, snap["mu"], snap["sigma"])
    phi0 = snap["phi_prev"]
    v0 = snap["v"] @ phi0
    assert v0 == pytest.approx(snap["mem"][4], rel=1e-12, abs=1e-15)
    r = 0.5 * x1[0] ** 2  # the reward on the normalised error
    xs0 = snap["x_prev"]
    k_prev = snap["w"] @ phi0
    floor = np.array([p.gain_min_factor, p.gain_min_factor, 0.0])
    assert np.all(k_prev > floor) and np.all(k_prev < p.gain_max_factor), "inside the box"

    def j_w(w: np.ndarray) -> float:
        # In normalised coordinates: ẽ(t+1) moves with the multipliers through a unit
        # Jacobian of sign J_p, Δẽ = −J_p Σ_g Δk̃_g x_g(t). With the paper's chain rule
        # V(t+1) moves too: y(t+1) shifts by −Δẽ·scale_e, each x_i(t+1) by Δẽ·scale_e/scale_i.
        dk = (w - snap["w"]) @ phi0
        de = -p.jacobian_sign * (dk @ xs0)
        x_next = x1 + de * scales[0] / scales
        v_next = snap["v"] @ _rbf(x_next, snap["mu"], snap["sigma"]) if gradient == "paper" else v1
        return 0.5 * (0.5 * x_next[0] ** 2 + p.gamma(LIMITS.dt_s) * v_next - v0) ** 2

    def j_v(v: np.ndarray) -> float:
        return 0.5 * (r + p.gamma(LIMITS.dt_s) * v1 - v @ phi0) ** 2

    def j_mu(mu: np.ndarray) -> float:
        return (
            0.5
            * (r + p.gamma(LIMITS.dt_s) * v1 - snap["v"] @ _rbf(snap["x_prev"], mu, snap["sigma"]))
            ** 2
        )

    def j_sigma(s: np.ndarray) -> float:
        return (
            0.5
            * (r + p.gamma(LIMITS.dt_s) * v1 - snap["v"] @ _rbf(snap["x_prev"], snap["mu"], s)) ** 2
        )

    grads = {
        "w": _fd_grad(j_w, snap["w"]),
        "v": _fd_grad(j_v, snap["v"]),
        "mu": _fd_grad(j_mu, snap["mu"]),
        "sigma": _fd_grad(j_sigma, snap["sigma"]),
    }
    rates = {"w": p.alpha_w, "v": p.alpha_v, "mu": p.alpha_mu, "sigma": p.alpha_sigma}
    ctl.update(ref, y_next)
    for name, grad in grads.items():
        step = getattr(ctl, name) - snap[name]
        assert np.abs(grad).max() > 0, name
        assert step == pytest.approx(-rates[name] * grad, rel=1e-5, abs=1e-12), name


def test_rl_apid_stays_bounded_and_stable_over_100k_cycles() -> None:
    ctl = RlApid(RlApidParams(), GAINS, LIMITS)
    drive = LinearDrive(DriveParams(load_cell_noise_n=0.05), seed=7)
    c = needle_compliance_at_c2_mm_per_n(CFG)
    rng = np.random.default_rng(1)
    y, n = 0.0, 100_000
    ref = np.repeat(rng.uniform(-4.0, 4.0, n // 2000), 2000)
    errors = np.empty(n)
    for k in range(n):
        u = ctl.update(float(ref[k]), y)
        assert abs(u) <= LIMITS.limit_mm + 1e-12
        y = drive.tick(u, needle_compliance_mm_per_n=c)
        errors[k] = ref[k] - drive.force_n
        if k % 997 == 0:
            assert np.all(ctl.gains >= 0) and np.all(ctl.gains <= ctl.gain_max + 1e-12)
            assert ctl.gains[0] >= 0.25 * GAINS.k_i - 1e-15
            assert np.all(ctl.sigma >= 0.2 - 1e-12) and np.all(ctl.sigma <= 5.0 + 1e-12)
            assert np.all(np.isfinite(ctl.w)) and np.all(np.isfinite(ctl.v))
    # Stable: in the last half second of every reference plateau the force has converged
    # (mean error below the load-cell offset plus a margin).
    plateau_ends = errors.reshape(-1, 2000)[:, -500:]
    assert np.all(np.abs(plateau_ends.mean(axis=1)) < 0.15)


def test_non_finite_measurement_keeps_the_command() -> None:
    ctl = _warm_controller()
    u, w = ctl.u, ctl.w.copy()
    assert ctl.update(-2.0, math.nan) == u
    assert np.array_equal(ctl.w, w)


def test_simc_rule() -> None:
    g = simc_gains(Fopdt(2.0, 0.02, 0.003), 0.001)
    kc = 0.02 / (2.0 * 0.006)
    assert g.k_p == pytest.approx(kc) and g.k_i == pytest.approx(kc * 0.001 / 0.02)
    assert g.k_d == 0.0


def test_velocity_pid_anti_windup() -> None:
    pid = VelocityPid(PidGains(0.5, 0.0, 0.0), CommandLimits(1.0, 1000.0, 0.001))
    for _ in range(1000):  # unreachable reference: u saturates and stays stored saturated
        u = pid.update(100.0, 0.0)
    assert u == 1.0
    assert pid.update(-100.0, 0.0) < 1.0  # comes off the limit on the very next cycle


def test_command_rate_limit() -> None:
    pid = VelocityPid(PidGains(10.0, 0.0, 0.0), CommandLimits(10.0, 50.0, 0.001))
    assert pid.update(5.0, 0.0) == pytest.approx(0.05)


def test_registry_and_unknown_name() -> None:
    for name in ("none", "feedforward", "pid", "pid-positional", "rl-apid"):
        assert make_controller(CFG, name).name == name
    with pytest.raises(ConfigError, match="unknown controller 'pdi'"):
        make_controller(CFG, "pdi")


def test_drive_plant_statics_dead_time_and_speed() -> None:
    p = DriveParams(load_cell_noise_n=0.0, load_cell_offset_n=0.0, dead_time_ms=3.0)
    d = LinearDrive(p)
    c = 0.13
    out = [d.tick(1.0, needle_compliance_mm_per_n=c) for _ in range(3000)]
    assert out[2] == 0.0 and out[3] > 0.0  # three ticks of dead time
    assert out[-1] == pytest.approx(p.contact_stiffness_n_per_mm / (1 + 5.0 * c), rel=1e-6)
    d = LinearDrive(p)
    for _ in range(4):
        d.tick(10.0, needle_at_c2_mm=0.0)
    before = d.position_mm
    d.tick(10.0, needle_at_c2_mm=0.0)
    assert d.position_mm - before == pytest.approx(p.max_speed_mm_s / p.tick_hz)


def test_drive_load_cell_offset_and_noise() -> None:
    d = LinearDrive(DriveParams(load_cell_noise_n=0.02, load_cell_offset_n=0.05), seed=3)
    y = np.array([d.tick(0.0, needle_compliance_mm_per_n=0.1) for _ in range(20000)])
    assert y.mean() == pytest.approx(0.05, abs=1e-3)
    assert y.std() == pytest.approx(0.02, rel=0.05)


def test_metrics_on_a_first_order_step() -> None:
    tau, dt = 0.05, 0.001
    t = np.arange(0.0, 1.0, dt)
    ref = np.where(t >= 0.1, 2.0, 0.0)
    y = np.where(t >= 0.1, 2.0 * (1 - np.exp(-(t - 0.1) / tau)), 0.0)
    u = np.where(t >= 0.1, 1.0, 0.0)
    m = run_metrics(t, ref, y, u)
    (step,) = m.steps
    assert step.overshoot_pct == 0.0
    assert step.rise_time_s == pytest.approx(math.log(9) * tau, abs=2 * dt)
    assert step.settling_time_s == pytest.approx(-math.log(0.025) * tau, abs=2 * dt)
    assert m.total_variation == pytest.approx(1.0)
    assert m.iae == pytest.approx(2.0 * tau, rel=0.03)
    assert m.chattering_per_s == 0.0


def test_metrics_overshoot_and_chattering() -> None:
    t = np.arange(0.0, 1.0, 0.001)
    ref = np.where(t >= 0.1, 1.0, 0.0)
    y = np.where(
        t >= 0.1,
        1.0
        + 0.2 * np.exp(-(t - 0.1) / 0.05) * np.sin((t - 0.1) * 60)
        + (1 - np.exp(-(t - 0.1) / 0.01))
        - 1.0,
        0.0,
    )
    u = 0.01 * (-1.0) ** np.arange(t.size)
    m = run_metrics(t, ref, y, u)
    assert m.steps[0].overshoot_pct > 5.0
    assert m.chattering_per_s == pytest.approx(999, abs=2)
