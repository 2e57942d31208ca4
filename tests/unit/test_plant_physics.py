"""The plant's physics that the controller's model does not have (issue 14): each [plant]
key's effect at firmware_sim, against a closed form where there is one. The equations are
in docs/design.md ("Physics the model does not have")."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from firmware_sim.drive import DriveParams, LinearDrive
from firmware_sim.fbg_emulator import EmulatorParams, FbgEmulator, FbgErrors, NeedleFbg
from firmware_sim.needle_fe import FENeedle, LayeredTissue, TissueLaw
from firmware_sim.plant import EndEffectorPlant
from firmware_sim.scenario import plant_params
from hilctl.config import HilctlConfig
from hilctl.core.fbg import CurvatureDecoder, wavelengths_nm
from hilctl.experiments.simulate import with_overrides

CFG = HilctlConfig()
LAYOUT = CFG.fbg.layout()
EI = CFG.needle.flexural_rigidity_n_mm2
L0, C2, K = 40.0, 20.0, 0.05


def _inserted(law: TissueLaw, depth_mm: float = 30.0, cutting_n: float = 0.3) -> FENeedle:
    """An FE needle inserted to ``depth_mm`` in 0.25 mm steps, settled at each."""
    needle = FENeedle(EI, L0, C2, LayeredTissue.homogeneous(L0, K), law=law)
    for d in np.arange(0.25, depth_mm + 1e-9, 0.25):
        sol = needle.solve(L0 + d, 0.0, cutting_n)
        needle.record_tip(L0 + d, sol.tip_mm)
        needle.settle(sol, 0.05)
    return needle


# --------------------------------------------------------------------------- stiffening


def test_stiffening_is_the_linear_tissue_for_small_deflections() -> None:
    """s(δ) = 1 + (δ/δ_s)²: with δ ≪ δ_s the needle is the linear one."""
    linear = _inserted(TissueLaw(), cutting_n=0.03)
    stiff = _inserted(TissueLaw(stiffening_mm=50.0), cutting_n=0.03)
    assert stiff.cut_u[-1] == pytest.approx(linear.cut_u[-1], rel=1e-4)


def _held(needle: FENeedle, force_n: float, iterations: int = 30) -> tuple[float, float]:
    """The tip at the reached depth under ``force_n``, settled to the law's fixed point;
    and the largest |δ| into the tissue."""
    l = needle.cut_z[-1]
    for _ in range(iterations):
        sol = needle.solve(l, force_n, 0.3)
        needle.settle(sol, 0.0)
    cz = np.asarray(needle.cut_z)
    return sol.tip_mm, float(np.max(np.abs(sol.deflection(cz) - np.asarray(needle.cut_u))))


def test_stiffening_takes_authority_from_the_force_and_the_solve_sits_on_the_law() -> None:
    """A corrective force pushes the needle off its cut path near the surface, where a
    stiffening tissue answers harder: the tip moves less per newton. Settled at a held
    depth, the secant stiffness the solve uses is s(δ) of the solution it gives."""
    law = TissueLaw(stiffening_mm=0.5)
    responses = []
    for needle in (_inserted(TissueLaw()), _inserted(law)):
        free, _ = _held(needle, 0.0)
        pushed, delta_max = _held(needle, 3.0)
        responses.append(pushed - free)
    assert delta_max > 0.5  # δ/δ_s > 1 somewhere: the law is in play
    assert responses[1] < 0.7 * responses[0]
    stiff = _inserted(law)
    _held(stiff, 3.0)
    sol = stiff.solve(stiff.cut_z[-1], 3.0, 0.3)
    delta = sol.deflection(np.asarray(stiff.cut_z)) - np.asarray(stiff.cut_u)
    np.testing.assert_allclose(law.secant(np.asarray(stiff._delta)), law.secant(delta), atol=1e-6)


# --------------------------------------------------------------------------- relaxation


def test_the_reaction_under_a_held_deflection_relaxes_as_the_sls_exponential() -> None:
    """q(t) = K·δ·((1 − f) + f·e^(−t/τ)) at every cut-path point, δ held."""
    f, tau = 0.4, 2.0
    needle = _inserted(TissueLaw(relaxation_fraction=f, relaxation_time_s=tau), cutting_n=0.3)
    needle._creep = [0.0] * len(needle.cut_z)  # the deflection applied at t = 0
    held = needle.solve(L0 + 30.0, 0.0, 0.3)
    cz = np.asarray(needle.cut_z)
    delta = held.deflection(cz) - np.asarray(needle.cut_u)
    inside = (cz > L0 + 1.0) & (np.abs(delta) > 1e-3)
    assert inside.sum() > 50
    t = 0.0
    for dt in (0.1, 0.4, 0.5, 1.0, 2.0, 3.0):
        needle.settle(held, dt)
        t += dt
        q = needle.tissue_reaction(held)[inside]
        expected = K * delta[inside] * ((1 - f) + f * math.exp(-t / tau))
        np.testing.assert_allclose(q, expected, rtol=1e-12)


def test_a_needle_held_in_a_relaxing_tissue_creeps_to_the_relaxed_solution() -> None:
    """Loads and depth held: after many τ the needle is where a linear tissue of stiffness
    (1 − f)K on the same cut path puts it."""
    f, tau = 0.5, 1.0
    needle = _inserted(TissueLaw(relaxation_fraction=f, relaxation_time_s=tau))
    relaxed = FENeedle(EI, L0, C2, LayeredTissue.homogeneous(L0, (1 - f) * K))
    relaxed.cut_z, relaxed.cut_u = list(needle.cut_z), list(needle.cut_u)
    l = L0 + 30.0
    start = needle.solve(l, 0.0, 0.3).tip_mm
    for _ in range(200):  # 20 τ in 0.1 τ steps
        sol = needle.solve(l, 0.0, 0.3)
        needle.settle(sol, 0.1 * tau)
    end = needle.solve(l, 0.0, 0.3).tip_mm
    assert abs(end) > abs(start) * 1.02  # it crept
    assert end == pytest.approx(relaxed.solve(l, 0.0, 0.3).tip_mm, rel=1e-3)


def _stand_after(cfg: HilctlConfig, seconds: float) -> tuple[float, float]:
    """The plant's tip when the stage stops at 20 mm (inserted at 20 mm/s), and after
    ``seconds`` standing still, the drive holding its pusher at 0."""
    plant = EndEffectorPlant(plant_params(cfg), LAYOUT, seed=0)
    plant.stage_enabled, plant.speed_mm_s, plant.target_depth_mm = True, 20.0, 20.0
    while plant.depth_mm < 20.0:
        plant.tick()
    for _ in range(200):  # the drive settles
        plant.tick()
    before = plant.true_tip_mm()
    for _ in range(round(seconds * 1000)):
        plant.tick()
    return before, plant.true_tip_mm()


def test_a_relaxing_plant_creeps_while_the_stage_stands_still() -> None:
    """τ = 5 s against a 1 s insertion: standing still for 2τ, the tip moves on as the
    tissue relaxes (it stays put in an elastic tissue)."""
    relaxing = with_overrides(CFG, plant={"relaxation_fraction": 0.5, "relaxation_time_s": 5.0})
    before, after = _stand_after(relaxing, 10.0)
    e_before, e_after = _stand_after(CFG, 10.0)
    assert abs(after - before) > 20 * abs(e_after - e_before)
    assert abs(after - before) > 0.01


# --------------------------------------------------------------------------- axial friction


def test_axial_friction_is_a_compressive_common_mode_at_each_grating() -> None:
    """ε = −μ·min(p, d)/(E·A) at the grating p from the tip, d inserted: the decoder's
    common mode, not a curvature."""
    mu = 0.05
    cfg = with_overrides(
        CFG,
        plant={"axial_friction_n_per_mm": mu},
        scenario={"fbg_noise_pm": 0.0, "fbg_drift_k": 0.0},
    )
    params = plant_params(cfg)
    plant = EndEffectorPlant(params, LAYOUT, seed=0)
    plant.stage_enabled, plant.speed_mm_s, plant.target_depth_mm = True, 20.0, 60.0
    frames = []
    while plant.depth_mm < 60.0:
        frames = plant.tick()
    n = CFG.needle
    ea = n.youngs_modulus_mpa * math.pi / 4 * (n.outer_diameter_mm**2 - n.inner_diameter_mm**2)
    p = np.asarray(LAYOUT.grating_positions_from_tip_mm)
    expected = -mu * np.minimum(p, plant.depth_mm) / ea
    _, _, common = CurvatureDecoder(LAYOUT).curvatures(frames[-1].wavelengths_nm)
    np.testing.assert_allclose(common, expected, rtol=1e-6, atol=1e-12)
    assert params.axial_rigidity_n == pytest.approx(ea)


# --------------------------------------------------------------------------- FBG errors


def _needle(**errors: float) -> NeedleFbg:
    return NeedleFbg.draw(LAYOUT, FbgErrors(**errors), seed=3)


def test_a_needle_as_built_is_drawn_from_its_seed_alone() -> None:
    a, b = _needle(position_sd_mm=0.5), _needle(position_sd_mm=0.5)
    np.testing.assert_array_equal(a.positions_from_tip_mm, b.positions_from_tip_mm)
    nominal = np.asarray(LAYOUT.grating_positions_from_tip_mm)
    off = a.positions_from_tip_mm - nominal
    assert 0.0 < np.abs(off).max() < 2.5
    assert NeedleFbg.draw(LAYOUT, FbgErrors(), 3).gain.tolist() == np.ones(LAYOUT.shape).tolist()


def test_the_emulator_sees_the_needle_as_built() -> None:
    """Angles and gains off: the wavelengths are the forward model with the drawn angles,
    the strain part scaled per grating by the drawn gain."""
    needle = _needle(angle_sd_deg=3.0, gain_sd=0.05)
    emu = FbgEmulator(LAYOUT, EmulatorParams(noise_pm=0.0, drift_k=0.0), needle=needle)
    kx, ky = np.linspace(-2e-3, 3e-3, 6), np.linspace(1e-3, -1e-3, 6)
    got = emu.frames(1.0, kx, ky)[0].wavelengths_nm
    true_layout = replace(LAYOUT, fibre_angles_deg=tuple(needle.angles_deg))
    lam0 = np.asarray(LAYOUT.center_wavelengths_nm)
    expected = lam0 + (wavelengths_nm(true_layout, kx, ky) - lam0) * needle.gain
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    assert np.abs(needle.angles_deg - np.asarray(LAYOUT.fibre_angles_deg)).max() > 0.1


def test_the_plant_samples_the_curvature_where_the_gratings_really_are() -> None:
    cfg = with_overrides(CFG, plant={"fbg_position_error_sd_mm": 1.0})
    plant = EndEffectorPlant(plant_params(cfg), LAYOUT, seed=5)
    assert np.allclose(plant._positions, plant.needle_fbg.positions_from_tip_mm)
    nominal = np.asarray(LAYOUT.grating_positions_from_tip_mm)
    assert not np.allclose(plant._positions, nominal)
    track = EndEffectorPlant(plant_params(cfg), LAYOUT, seed=1005, needle_seed=5)
    np.testing.assert_array_equal(track._positions, plant._positions)  # the same needle


def test_a_temperature_gradient_differs_between_fibres_by_its_size_once_warm() -> None:
    g = 2.0
    needle = _needle(temperature_gradient_k=g)
    emu = FbgEmulator(LAYOUT, EmulatorParams(noise_pm=0.0, drift_k=15.0), needle=needle)
    zero = np.zeros(6)
    cold = emu.frames(0.0, zero, zero)[0].wavelengths_nm
    warm = emu.frames(60.0, zero, zero)[0].wavelengths_nm
    s_t = LAYOUT.temperature_sensitivity_pm_per_k * 1e-3
    assert np.ptp(cold[:, 0]) == pytest.approx(0.0, abs=1e-12)  # on the bench: no gradient
    assert np.ptp(warm[:, 0]) == pytest.approx(g * s_t, rel=1e-9)  # in the body: G between fibres
    assert np.mean(warm[:, 0] - cold[:, 0]) == pytest.approx(15.0 * s_t, rel=1e-9)


# --------------------------------------------------------------------------- drive, load cell


def _step(params: DriveParams, ticks: int, setpoint: float = 0.05) -> np.ndarray:
    drive = LinearDrive(params, seed=0)
    return np.asarray([(drive.tick(setpoint), drive.position_mm)[1] for _ in range(ticks)])


def test_the_drive_factors_scale_the_time_constant_and_the_dead_time() -> None:
    """A small step (no speed limit): x(t) = x_sp(1 − e^(−(t − T_d)/τ)) in the discrete
    form, with τ and T_d scaled by their factors."""
    quiet = DriveParams(load_cell_noise_n=0.0)
    cfg = with_overrides(
        CFG,
        plant={"drive_time_constant_factor": 1.5, "drive_dead_time_factor": 2.0},
        drive={"load_cell_noise_n": 0.0},
    )
    scaled = plant_params(cfg).drive
    assert scaled.time_constant_ms == 30.0 and scaled.dead_time_ms == 4.0
    for p in (quiet, scaled):
        x = _step(p, 200)
        dead = round(p.dead_time_ms)
        assert np.all(x[:dead] == 0.0) and x[dead] > 0.0
        a = (1.0 / p.tick_hz) / (p.time_constant_ms / 1000.0)
        k = np.arange(1, 200 - dead + 1)
        np.testing.assert_allclose(x[dead:], 0.05 * (1 - (1 - a) ** k), rtol=1e-9)


def test_the_contact_stiffness_factor_sets_the_static_force() -> None:
    """F = k_c x /(1 + k_c C) once the pusher has settled."""
    cfg = with_overrides(CFG, plant={"contact_stiffness_factor": 0.6})
    p = replace(plant_params(cfg).drive, load_cell_noise_n=0.0)
    drive = LinearDrive(p, seed=0)
    for _ in range(2000):
        drive.tick(0.4, needle_compliance_mm_per_n=0.1)
    kc = 5.0 * 0.6
    assert drive.force_n == pytest.approx(kc * 0.4 / (1 + kc * 0.1), rel=1e-6)


def test_the_load_cell_reads_with_its_gain_error_and_drifts() -> None:
    cfg = with_overrides(CFG, plant={"load_cell_gain_error": 0.05, "load_cell_drift_n_per_s": 0.01})
    p = replace(plant_params(cfg).drive, load_cell_noise_n=0.0)
    drive = LinearDrive(p, seed=0)
    readings = [drive.tick(0.4, needle_compliance_mm_per_n=0.1) for _ in range(5000)]
    t = np.arange(1, 5001) / 1000.0
    force = drive.force_n  # settled long before the end
    expected_end = 1.05 * force + p.load_cell_offset_n + 0.01 * t[-1]
    assert readings[-1] == pytest.approx(expected_end, rel=1e-9)
    assert readings[-1] - readings[-1001] == pytest.approx(0.01 * 1.0, rel=1e-6)  # 1 s of drift


def test_the_plants_nodal_curvature_is_the_mean_of_the_element_ends() -> None:
    """The compiled per-step curvature (firmware_sim.plant) against FESolution's own
    per-element ends, meaned where two elements meet, on a layered needle's solution."""
    from firmware_sim.plant import _nodal_curvature

    tissue = LayeredTissue(40.0, ((10.0, 0.03), (math.inf, 0.08)), heterogeneity=0.2, seed=3)
    needle = FENeedle(2.0e6, 40.0, 20.0, tissue, extra_nodes_mm=tissue.boundaries_mm())
    for d in np.arange(0.5, 30.0, 0.5):
        needle.step(40.0 + d, 1.5, 0.4)
    sol = needle.solve(40.0 + 30.25, -2.0, 0.4)
    left, right = sol.curvature_ends()
    expected = np.concatenate([[left[0]], 0.5 * (right[:-1] + left[1:]), [right[-1]]])
    got = _nodal_curvature(sol.z_mm, sol.w_mm, sol.theta)
    np.testing.assert_array_equal(got, expected)


def test_the_mesh_has_every_interface_inside_the_cut_path_and_no_node_twice() -> None:
    tissue = LayeredTissue(40.0, ((4.0, 0.03), (6.0, 0.05), (math.inf, 0.08)))
    needle = FENeedle(2.0e6, 40.0, 20.0, tissue, extra_nodes_mm=tissue.boundaries_mm())
    for d in (0.3, 3.9, 4.0, 7.7, 12.0):
        needle.step(40.0 + d, 0.0, 0.4)
        z = needle._mesh(40.0 + d + 0.25)
        assert np.all(np.diff(z) > 1e-9)
        for edge in tissue.boundaries_mm():
            if edge < needle.cut_z[-1]:
                assert np.min(np.abs(z - edge)) < 1e-12
