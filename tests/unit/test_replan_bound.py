"""The replan's force bound follows the controller's measured overshoot (hilctl/control/
replanner.py, ``Replanner.force_bound``): the margin under F_max is what the force has been
seen to need, so that the measured force, not only the reference, stays at F_max."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from hilctl.config import HilctlConfig
from hilctl.control.recorder import COLUMNS, Recorder
from hilctl.control.replanner import Replanner
from hilctl.core.needle import RitzModel
from hilctl.experiments.simulate import with_overrides

F_MAX = HilctlConfig().plan.max_force_n


def _replanner(**loop: object) -> Replanner:
    cfg = with_overrides(HilctlConfig(), loop=loop)
    return Replanner(cfg, RitzModel(cfg.needle_params()), cfg.geometry.guide_to_tissue_mm)


def _append(rec: Recorder, ref: float, force: float) -> None:
    row = [math.nan] * len(COLUMNS)
    row[COLUMNS.index("force_reference_n")] = ref
    row[COLUMNS.index("force_measured_n")] = force
    rec.add(tuple(row))


def _record(ref: np.ndarray, force: np.ndarray) -> Recorder:
    rec = Recorder(capacity=ref.size)
    for r, f in zip(ref, force, strict=True):
        _append(rec, float(r), float(f))
    return rec


def _step_with_overshoot(peak_n: float, n: int = 600) -> tuple[np.ndarray, np.ndarray]:
    """A −3.8 N reference step and a force that runs past it by about half ``peak_n`` and
    settles (a damped 4 Hz ring, slow enough for the 20 Hz low-pass to pass most of it)."""
    t = np.arange(n) / 1000.0
    ref = np.where(t > 0.01, -3.8, 0.0)
    ts = np.clip(t - 0.01, 0.0, None)
    ring = np.exp(-ts / 0.05) * np.sin(2 * math.pi * 4.0 * ts) / 0.56
    force = ref * (1.0 - np.exp(-ts / 0.01)) - peak_n * ring * (t > 0.01)
    return ref, force


def test_the_bound_is_f_max_less_the_filtered_overshoot() -> None:
    rp = _replanner()
    assert rp.force_bound(Recorder(capacity=4)) == pytest.approx(F_MAX)  # nothing seen yet
    ref, force = _step_with_overshoot(0.3)
    raw = float(np.max(np.sign(ref) * (force - ref)))
    assert raw > 0.1
    bound = rp.force_bound(_record(ref, force))
    assert F_MAX - raw <= bound < F_MAX - 0.8 * raw  # most of a 4 Hz overshoot passes 20 Hz


def test_noise_alone_does_not_eat_the_margin() -> None:
    """Load-cell noise at the bound (0.02 N, white) is what the low-pass is for: raw, its
    peaks over 16 000 samples reach ~0.08 N; filtered at 20 Hz, a fifth of that."""
    rng = np.random.default_rng(0)
    ref = np.full(16_000, -3.8)
    force = ref + rng.normal(0.0, 0.02, ref.size)
    bound = _replanner().force_bound(_record(ref, force))
    assert F_MAX - 0.03 < bound < F_MAX


def test_the_margin_only_grows_and_has_a_floor() -> None:
    rp = _replanner()
    ref, force = _step_with_overshoot(0.15)
    rec = _record(ref, force)
    first = rp.force_bound(rec)
    for r in ref[:100]:  # later rows without overshoot: the margin stays
        _append(rec, float(r), float(r))
    assert rp.force_bound(rec) == first
    big = _replanner().force_bound(_record(*_step_with_overshoot(2.0)))
    assert big == pytest.approx(0.9 * F_MAX)  # replan_force_fraction_min


def test_a_lost_sample_is_no_overshoot_and_fixed_ignores_the_force() -> None:
    ref, force = _step_with_overshoot(0.15)
    force[300] = math.nan
    assert math.isfinite(_replanner().force_bound(_record(ref, force)))
    fixed = _replanner(replan_bound="fixed", replan_force_fraction=0.95)
    assert fixed.force_bound(_record(ref, force)) == pytest.approx(0.95 * F_MAX)


def test_a_force_lagging_a_falling_reference_is_not_an_overshoot() -> None:
    """At the reference's slew (50 N/s) a 20 ms drive lags ~1 N behind a reference that
    falls from the bound: further out than asked, but no overshoot, so it takes no margin."""
    t = np.arange(1000) / 1000.0
    ref = np.where(t < 0.3, -3.8, np.minimum(-3.8 + 50.0 * (t - 0.3), -0.5))
    lag = math.exp(-1.0 / 20.0)  # a 20 ms first-order lag at 1 kHz
    force = lfilter([1.0 - lag], [1.0, -lag], ref, zi=[-3.8 * lag])[0]
    assert float(np.max(np.sign(ref) * (force - ref))) > 0.5  # the lag, raw
    assert _replanner().force_bound(_record(ref, force)) > F_MAX - 0.02
