"""The oracle (``hilctl oracle``): verified against the plant, not asserted.

- its profile, sent to firmware_sim over CAN open loop, lands where the oracle says;
- its no-force figure is the ``none`` run's;
- on a small linear case it equals a brute-force search over a grid of profiles;
- no random bounded profile beats it;
- the tangent it linearises with is the plant's own derivative (finite differences);
- it keeps the loop's constraints (the force limit, no force past d_l2).
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hilctl.config import load_config, parse_config
from hilctl.experiments.oracle import find_oracle, weights
from hilctl.experiments.oracle.forward import Knots, OpenLoop
from hilctl.experiments.oracle.replay import replay
from hilctl.experiments.oracle.solve import best_profile
from hilctl.experiments.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "config" / "scenarios"


def _short(f_max: float, **plant: float) -> object:
    """A short insertion (24 mm at 10 mm/s, force to 12 mm) on the nominal needle."""
    return parse_config(
        {
            "insertion": {"depth_mm": 24.0, "speed_mm_s": 10.0},
            "plan": {"force_stop_depth_mm": 12.0, "max_force_n": f_max},
            "seeds": {"depths_mm": [12.0, 24.0]},
            "plant": {"cutting_force_n": 0.45, **plant},
            "drive_identification": {"force_window_n": 0.2},  # below a small F_max
        }
    )


@pytest.mark.parametrize("scenario", ["physics-moderate", "layered-tissue"])
def test_the_profile_replayed_on_firmware_sim_over_can_lands_where_the_oracle_says(
    scenario: str,
) -> None:
    cfg = load_config(SCENARIOS / f"{scenario}.toml")
    found = find_oracle(cfg, seed=3, variants=False)
    tip, seed_tips = replay(OpenLoop(cfg, 3), found.best.trajectory)
    assert abs(tip - found.best.trajectory.final_tip_mm) <= 0.02
    np.testing.assert_allclose(seed_tips, found.best.trajectory.seed_tips_mm, atol=0.02)
    # And it is a correction: the oracle reaches the target on these shipped scenarios.
    assert abs(found.best.trajectory.final_tip_mm) < 0.02 < abs(found.none.final_tip_mm)


def test_the_no_force_figure_is_the_none_run() -> None:
    cfg = load_config(SCENARIOS / "physics-moderate.toml")
    found = find_oracle(cfg, seed=0, variants=False)
    none = simulate(cfg, "none", seed=0)["tip_deflection_final_mm"]
    assert found.none.final_tip_mm == pytest.approx(none, abs=0.002)


def test_the_oracle_keeps_the_loops_constraints() -> None:
    cfg = load_config(SCENARIOS / "nominal.toml")
    found = find_oracle(cfg, seed=1, variants=False)
    traj = found.best.trajectory
    plant = OpenLoop(cfg, 1)
    assert np.max(np.abs(found.best.forces)) <= cfg.plan.max_force_n
    assert np.max(np.abs(plant.profile_force_n(traj))) <= cfg.plan.max_force_n * 1.01
    # Past d_l2 (and the drive's lag, 0.25 mm at 5 mm/s) the force is gone.
    past = plant.depth_mm >= cfg.plan.force_stop_depth_mm + 0.25
    assert np.max(np.abs(traj.force_n[: plant.depth_mm.size][past])) < 0.05
    assert found.best.converged


def test_on_a_small_linear_case_it_equals_a_brute_force_grid_search() -> None:
    # Bound by the force (0.3 N cannot undo the bevel's drift): the best is on the grid's
    # corners, and the oracle must find exactly it.
    cfg = _short(0.3)
    plant = OpenLoop(cfg, 0)
    knots = Knots.every(4.0, 12.0)
    found = best_profile(plant, knots, 0.3, 0.0, weights(cfg))
    levels = np.linspace(-0.3, 0.3, 5)
    grid = [
        abs(plant.run(knots, np.asarray(p)).final_tip_mm)
        for p in itertools.product(levels, repeat=len(knots))
    ]
    assert abs(found.trajectory.final_tip_mm) == pytest.approx(min(grid), abs=1e-3)


@pytest.mark.parametrize(
    "plant", [{}, {"stiffening_mm": 1.0, "relaxation_fraction": 0.4, "relaxation_time_s": 1.0}]
)
def test_no_random_bounded_profile_beats_it(plant: dict[str, float]) -> None:
    f_max = 0.3  # force-bound: the best is as far as the force goes
    cfg = _short(f_max, **plant)
    found = find_oracle(cfg, seed=2, variants=False)
    best = abs(found.best.trajectory.final_tip_mm)
    assert best > 0.05  # bound indeed: a profile could come closer if it were not
    sim = OpenLoop(cfg, 2)
    knots = found.best.knots
    rng = np.random.default_rng(0)
    draws = [rng.uniform(-f_max, f_max, len(knots)) for _ in range(150)]
    draws += [f_max * rng.choice([-1.0, 1.0], len(knots)) for _ in range(50)]
    draws += [np.full(len(knots), -f_max), np.full(len(knots), f_max)]
    tips = [abs(sim.run(knots, p).final_tip_mm) for p in draws]
    assert min(tips) >= best - 0.002


@pytest.mark.parametrize("plant", [{}, {"relaxation_fraction": 0.4, "relaxation_time_s": 1.0}])
def test_the_tangent_is_the_plants_derivative(plant: dict[str, float]) -> None:
    # A linear-elastic tissue, relaxing or not: the needle is linear in the force, and the
    # tangent exact (what is left is the DriveCommand's 10 µm resolution).
    cfg = _short(4.0, **plant)
    sim = OpenLoop(cfg, 0)
    knots = Knots.every(2.0, 12.0)
    forces = np.full(len(knots), -1.0)
    slope = sim.run(knots, forces, tangent=True).d_final
    assert slope is not None
    h = 0.2
    diff = []
    for j in range(len(knots)):
        up, down = forces.copy(), forces.copy()
        up[j] += h
        down[j] -= h
        diff.append((sim.run(knots, up).final_tip_mm - sim.run(knots, down).final_tip_mm) / (2 * h))
    np.testing.assert_allclose(slope, diff, rtol=2e-3, atol=1e-6)


def test_the_command_line_gives_the_keys_and_a_bad_file_one_line(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "hilctl", "oracle", str(SCENARIOS / "nominal.toml"), "--json"],
        capture_output=True, text=True, check=True, timeout=300,
    )  # fmt: skip
    got = json.loads(out.stdout)
    for key in (
        "final_tip_oracle_mm", "final_tip_none_mm", "reduction_oracle_pct",
        "path_rms_oracle_mm", "profile", "variants", "force_reference_tv_n",
    ):  # fmt: skip
        assert key in got
    assert set(got["variants"]) == {"force_limit_1p5x", "full_depth"}
    assert got["profile"]["force_n"][-1] == 0.0
    assert got["profile"]["depth_mm"][-1] == 60.0
    bad = tmp_path / "bad.toml"
    bad.write_text("[plan]\nmax_forse_n = 4.0\n", encoding="utf-8")
    res = subprocess.run(
        [sys.executable, "-m", "hilctl", "oracle", str(bad)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1
