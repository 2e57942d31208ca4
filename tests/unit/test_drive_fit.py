"""The drive identification's numerical parts: the excitation (hilctl/core/drive_excitation.py)
stays in its force window and its speed, and ends at once when either would be left; the fit
(hilctl/core/drive_fit.py) gives back a known drive, firmware_sim's own drive model."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.drive import DriveParams, LinearDrive
from hilctl.core.drive_excitation import Excitation, ExcitationParams, Phase
from hilctl.core.drive_fit import delayed, fit_drive, held_gains, simulate

DT = 0.001
COMPLIANCE = 0.129  # the nominal needle's at c2 (mm/N)


def _excite(drive: LinearDrive, excitation: Excitation) -> tuple[np.ndarray, np.ndarray]:
    """The loop's order: the force seen this cycle, the setpoint for the next tick."""
    force = drive.tick(0.0, needle_compliance_mm_per_n=COMPLIANCE)
    u, y = [], []
    while not excitation.finished:
        u.append(excitation.update(0.0, force))
        y.append(force)
        force = drive.tick(u[-1], needle_compliance_mm_per_n=COMPLIANCE)
    return np.array(u), np.array(y)


def _excitation(**cfg: float) -> Excitation:
    return Excitation(ExcitationParams(**cfg), 3.04, 20.0, 10.0, DT)


def test_a_known_drive_is_given_back_within_its_noise() -> None:
    """τ 26 ms, 3 ms of dead time, 3.5 N/mm of contact behind the needle's compliance, a
    noisy load cell with an offset: the fit's values within a few of its own standard
    deviations (and far within the 5 % and 0.5 ms the rig's goal asks)."""
    truth = DriveParams(time_constant_ms=26.0, dead_time_ms=3.0, contact_stiffness_n_per_mm=3.5,
                        load_cell_noise_n=0.02, load_cell_offset_n=0.05)  # fmt: skip
    excitation = _excitation()
    u, y = _excite(LinearDrive(truth, seed=1), excitation)
    fit = fit_drive(u, y, DT, (excitation.probe_gain_n_per_mm, 20.0, excitation.rest_offset_n))
    gain = 3.5 / (1.0 + 3.5 * COMPLIANCE)
    assert fit.gain_n_per_mm == pytest.approx(gain, rel=0.005)
    assert fit.time_constant_ms == pytest.approx(26.0, rel=0.02)
    assert fit.delay_cycles - 1.0 == pytest.approx(3.0, abs=0.1)  # the drive's dead time
    assert fit.offset_n == pytest.approx(0.05, abs=0.005)
    assert fit.residual_rms_n == pytest.approx(0.02, rel=0.1)  # what is left is the noise
    assert 0 < fit.time_constant_sd < 0.5 and 0 < fit.delay_sd < 0.2 and 0 < fit.gain_sd < 0.02


def test_the_excitation_stays_in_its_window_and_below_the_drives_speed() -> None:
    """The setpoint never ramps faster than speed_fraction × the largest speed, and the
    force never leaves its window, whatever the drive's gain (half or twice the config's)."""
    for kc in (1.5, 3.5, 12.0):
        truth = DriveParams(contact_stiffness_n_per_mm=kc, load_cell_noise_n=0.02)
        excitation = _excitation(force_window_n=1.0)
        u, y = _excite(LinearDrive(truth, seed=2), excitation)
        assert excitation.failure == "" and excitation.amplitude_mm > 0
        assert np.max(np.abs(np.diff(u))) <= 0.8 * 20.0 * DT + 1e-12
        assert np.max(np.abs(y - excitation.rest_offset_n)) <= 1.0
        assert excitation.force_n_max <= 1.0
        assert u.size * DT == pytest.approx(excitation.planned_s, abs=DT)


def test_a_force_beyond_the_window_ends_the_excitation_at_once() -> None:
    excitation = _excitation(force_window_n=1.0)
    for _ in range(400):  # the rest, then the probe
        excitation.update(0.0, 0.1)
    assert not excitation.finished
    excitation.update(0.0, 1.2)  # 1.1 N off the rest's 0.1 N
    assert excitation.finished and "left its window" in excitation.failure


def test_a_drive_that_does_not_answer_the_probe_ends_it() -> None:
    excitation = _excitation()
    while not excitation.finished:
        excitation.update(0.0, 0.05)  # the force never moves
    assert "did not respond" in excitation.failure
    assert excitation.phase == Phase.DONE and excitation.amplitude_mm == 0.0


def test_a_delay_of_whole_and_fractional_cycles() -> None:
    u = np.array([0.0, 1.0, 2.0, 3.0])
    assert delayed(u, 0.0).tolist() == [0.0, 1.0, 2.0, 3.0]
    assert delayed(u, 2.0).tolist() == [0.0, 0.0, 0.0, 1.0]
    assert delayed(u, 1.5).tolist() == [0.0, 0.0, 0.5, 1.5]


def test_the_model_is_firmware_sims_drive() -> None:
    """simulate() and firmware_sim's drive step alike (no noise, no speed limit reached):
    the model the fit uses is the drive's own, not an approximation of it."""
    truth = DriveParams(time_constant_ms=25.0, dead_time_ms=3.0, contact_stiffness_n_per_mm=4.0,
                        load_cell_noise_n=0.0, load_cell_offset_n=0.1)  # fmt: skip
    drive = LinearDrive(truth)
    u = np.repeat([0.0, 0.2, -0.1, 0.0], 60)
    y = [drive.tick(0.0, needle_compliance_mm_per_n=COMPLIANCE)]
    y += [drive.tick(v, needle_compliance_mm_per_n=COMPLIANCE) for v in u[:-1]]
    gain = 4.0 / (1.0 + 4.0 * COMPLIANCE)
    model = simulate(u, DT, gain, 25.0, 4.0, 0.1)  # 3 ms of dead time and the loop's cycle
    assert np.max(np.abs(model - np.array(y))) < 1e-9


def test_held_gains_are_read_from_each_held_level() -> None:
    u = np.repeat([0.0, 0.5, -0.5, 0.0], 100)
    force = 2.0 * u + 0.1
    assert held_gains(u, force, 0.1, 20) == pytest.approx([2.0, 2.0])
