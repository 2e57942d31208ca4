"""The online tissue estimate (core/identify.py), the replan's segments and the reference slew."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from hilctl.config import load_config
from hilctl.core.identify import IdentifySettings, TissueIdentifier
from hilctl.core.needle import CutPath, NeedleParams, RitzModel
from hilctl.core.parts import whole
from hilctl.errors import ConfigError
from hilctl.experiments.simulate import run_lockstep, simulate, with_overrides

ROOT = Path(__file__).resolve().parents[2]
NOMINAL = NeedleParams()
L0 = NOMINAL.guide_to_tissue_mm


def _measured_insertion(
    stiffness: float, cutting_force: float, forces_by_depth, depth_mm: float = 40.0
) -> tuple[CutPath, np.ndarray, np.ndarray]:
    """A 'measured' insertion made by the Ritz model itself with the given true tissue: the
    cut path every 0.25 mm and one (depth, force) sample per 0.05 mm."""
    truth = RitzModel(dataclasses.replace(NOMINAL, stiffness_n_per_mm2=stiffness))
    truth.set_tissue(stiffness, cutting_force)
    depths = np.arange(0.25, depth_mm + 1e-9, 0.25)
    step_forces = np.array([forces_by_depth(d - 0.125) for d in depths])
    cut = CutPath(L0, 0.0)
    truth.run_steps(cut, depths, step_forces)
    samples = np.arange(0.0, depth_mm + 1e-9, 0.05)
    return cut, samples, np.array([forces_by_depth(d) for d in samples])


def _feed(ident: TissueIdentifier, cut: CutPath, depth: np.ndarray, force: np.ndarray) -> None:
    """Windows as the loop adds them: one per millimetre, from what was measured by then."""
    for d in np.arange(1.0, depth[-1] + 1e-9, 1.0):
        n = int(np.searchsorted(cut.z_mm, L0 + d + 1e-9))
        upto = int(np.searchsorted(depth, d, side="right"))
        whole(ident.add_window(cut.truncated(n), L0, depth[:upto], force[:upto]))


def test_recovers_the_bevel_force_of_a_plant_that_the_model_can_represent() -> None:
    cut, depth, force = _measured_insertion(0.05, 0.39, lambda d: -3.0 if d > 5.0 else 0.0)
    model = RitzModel(NOMINAL)
    ident = TissueIdentifier(model, IdentifySettings(), 0.05, 0.3)
    _feed(ident, cut, depth, force)
    est = ident.estimate
    assert est.windows >= 35
    assert est.cutting_force_n == pytest.approx(0.39, abs=0.005)
    assert est.stiffness_n_per_mm2 == 0.05  # the default grid keeps K
    # The fits leave the model's own tissue as it was.
    assert (model.stiffness_n_per_mm2, model.cutting_force_n) == (0.05, 0.3)


def test_with_a_grid_it_recovers_k_when_the_force_changes() -> None:
    # K shows in how the needle answers a change of force: a square wave of ±3 N.
    cut, depth, force = _measured_insertion(
        0.065, 0.39, lambda d: 3.0 if int(d // 6) % 2 else -3.0, depth_mm=50.0
    )
    grid = (0.6, 0.7, 0.8, 0.9, 1.0, 1.15, 1.3, 1.45, 1.6)
    settings = IdentifySettings(stiffness_factors=grid, memory_mm=1000.0)
    ident = TissueIdentifier(RitzModel(NOMINAL), settings, 0.05, 0.3)
    _feed(ident, cut, depth, force)
    est = ident.estimate
    assert est.stiffness_n_per_mm2 == pytest.approx(0.065, rel=0.08)
    assert est.cutting_force_n == pytest.approx(0.39, rel=0.05)


def test_nothing_to_fit_leaves_the_prior() -> None:
    ident = TissueIdentifier(RitzModel(NOMINAL), IdentifySettings(start_depth_mm=5.0), 0.05, 0.3)
    cut = CutPath(L0, 0.0)
    for z in np.arange(0.25, 4.0, 0.25):
        cut.append(L0 + z, 0.01 * z)
    depth = np.arange(0.0, 4.0, 0.05)
    est = whole(ident.add_window(cut, L0, depth, np.zeros_like(depth)))
    assert (est.stiffness_n_per_mm2, est.cutting_force_n, est.windows) == (0.05, 0.3, 0)


def test_old_windows_fade_so_a_change_of_tissue_is_followed() -> None:
    # The bevel force is 0.3 N for 30 mm, then 0.45 N: a plant made of two runs.
    first, _, _ = _measured_insertion(0.05, 0.3, lambda d: -2.0, depth_mm=30.0)
    truth = RitzModel(NOMINAL)
    truth.set_tissue(0.05, 0.45)
    more = np.arange(30.25, 60.0 + 1e-9, 0.25)
    cut = first.copy()
    truth.run_steps(cut, more, np.full(more.size, -2.0))
    depth = np.arange(0.0, 60.0 + 1e-9, 0.05)
    force = np.full(depth.size, -2.0)
    estimates = {}
    for memory in (10.0, 1e6):
        ident = TissueIdentifier(RitzModel(NOMINAL), IdentifySettings(memory_mm=memory), 0.05, 0.3)
        _feed(ident, cut, depth, force)
        estimates[memory] = ident.estimate.cutting_force_n
    assert estimates[10.0] == pytest.approx(0.45, abs=0.01)
    assert estimates[1e6] < 0.42  # without forgetting, the first half still weighs


def test_stiffness_grid_must_increase(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[identify]\nstiffness_factors = [1.0, 0.8]\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"identify\.stiffness_factors"):
        load_config(bad)


def test_the_force_reference_slews_and_the_removal_acts_at_once() -> None:
    cfg = with_overrides(
        load_config(ROOT / "config" / "scenarios" / "nominal.toml"),
        insertion={"depth_mm": 14.0},
        seeds={"depths_mm": [7.0, 14.0]},
        plan={"force_stop_depth_mm": 10.0},
        loop={"force_reference_slew_n_per_s": 25.0},
    )
    loop = run_lockstep(cfg, "rl-apid", seed=1).loop
    assert loop is not None
    rec = loop.recorder
    ref, depth = rec.column("force_reference_n"), rec.column("depth_mm")
    steps = np.abs(np.diff(ref))
    before_stop = depth[1:] + cfg.loop.lookahead_mm <= 10.0
    assert steps[before_stop].max() <= 25.0 / 1000.0 + 1e-12
    assert np.abs(ref).max() > 2.0  # it did move
    # Past d_l2 (from the look-ahead on) the reference is zero at once, not ramped.
    assert np.all(ref[depth + cfg.loop.lookahead_mm > 10.0 + 1e-9] == 0.0)


def test_identification_runs_in_the_loop_and_can_be_switched_off() -> None:
    base = with_overrides(
        load_config(ROOT / "config" / "scenarios" / "mismatch-30pct.toml"),
        insertion={"depth_mm": 20.0},
        seeds={"depths_mm": [10.0, 20.0]},
        plan={"force_stop_depth_mm": 15.0},
    )
    run = run_lockstep(base, "rl-apid", seed=0)
    on, loop = run.figures, run.loop
    assert loop is not None
    est = loop.tissue_estimate
    # The plant's bevel force is 0.39 N, the model's 0.3 N.
    assert est.windows > 5 and est.cutting_force_n > 0.35
    assert on["cutting_force_estimate_n"] == pytest.approx(est.cutting_force_n)
    off = simulate(with_overrides(base, identify={"enabled": False}), "rl-apid", seed=0)
    assert off["cutting_force_estimate_n"] == 0.3
    assert on["tip_deflection_final_mm"] != off["tip_deflection_final_mm"]


def test_a_failed_model_run_gives_no_force_and_no_exception(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import hilctl.control.replanner as replanner_module

    cfg = with_overrides(
        load_config(ROOT / "config" / "scenarios" / "nominal.toml"),
        insertion={"depth_mm": 8.0},
        seeds={"depths_mm": [8.0]},
        plan={"force_stop_depth_mm": 6.0},
    )
    real = replanner_module.insert_from_in_parts
    calls = {"n": 0}

    def failing(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        out = yield from real(*args, **kwargs)
        return out * np.nan if calls["n"] > 3 else out  # after the first replan's 3 runs

    monkeypatch.setattr(replanner_module, "insert_from_in_parts", failing)
    run = run_lockstep(cfg, "rl-apid", seed=0)
    out, loop = run.figures, run.loop
    assert loop is not None
    assert out["state"] == "done" and loop.pipeline.replanner.failed > 0
    assert loop.pipeline.replanner.force_n == 0.0
    # Nothing non-finite reached the drive or the estimate.
    assert np.isfinite(loop.recorder.column("command_mm")).all()
    assert math.isfinite(loop.tissue_estimate.cutting_force_n)
