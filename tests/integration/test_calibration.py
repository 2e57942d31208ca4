"""The lab's calibration workflow against a needle as built (issue 14): the emulated jig's
frames (``python -m firmware_sim.jig``) go into ``hilctl fbg calibrate``, and the [fbg] it
prints is used."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hilctl.cli import main
from hilctl.config import HilctlConfig
from hilctl.devtools.calibration import before_and_after
from hilctl.experiments.simulate import simulate, with_overrides

SHORT = with_overrides(
    HilctlConfig(),
    insertion={"depth_mm": 20.0},
    seeds={"depths_mm": [10.0, 20.0]},
    plan={"force_stop_depth_mm": 15.0},
)


def test_the_jig_and_fbg_calibrate_undo_angle_and_gain_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The workflow as a user runs it, from a scenario file: after calibration the tip
    estimate's error is back near a perfect needle's."""
    scenario = tmp_path / "needle.toml"
    scenario.write_text(
        "[insertion]\ndepth_mm = 20.0\n[seeds]\ndepths_mm = [10.0, 20.0]\n"
        "[plan]\nforce_stop_depth_mm = 15.0\n"
        "[plant]\nfbg_angle_error_sd_deg = 3.0\nfbg_gain_error_sd = 0.05\n",
        encoding="utf-8",
    )
    jig = tmp_path / "jig"
    out = subprocess.run(
        [sys.executable, "-m", "firmware_sim.jig", "--config", str(scenario), "--out", str(jig)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    sets = json.loads(out.stdout)["sets"]
    curved = [
        arg
        for name, (kx, ky) in sets.items()
        if name != "rest"
        for arg in ("--curved", str(jig / f"{name}.bin"), str(kx), str(ky))
    ]
    rest = str(jig / "rest.bin")
    assert main(["fbg", "calibrate", rest, "--config", str(scenario), *curved, "--json"]) == 0
    cal = json.loads(capsys.readouterr().out)
    uncalibrated = with_overrides(
        SHORT, plant={"fbg_angle_error_sd_deg": 3.0, "fbg_gain_error_sd": 0.05}
    )
    fbg = {k: cal[k] for k in ("center_wavelengths_nm", "calibration_per_mm")}
    cfg = with_overrides(uncalibrated, fbg=fbg)
    before = simulate(uncalibrated, "rl-apid", seed=0)["tip_estimate_rms_error_mm"]
    after = simulate(cfg, "rl-apid", seed=0)["tip_estimate_rms_error_mm"]
    perfect = simulate(SHORT, "rl-apid", seed=0)["tip_estimate_rms_error_mm"]
    assert after < 0.5 * before
    assert after < 1.5 * perfect


def test_a_uniform_curvature_jig_cannot_place_the_gratings() -> None:
    """What the jig cannot calibrate (docs/design.md): grating positions. The estimate's
    error with position errors stays what it was."""
    r = before_and_after(with_overrides(SHORT, plant={"fbg_position_error_sd_mm": 1.0}), 0)
    assert r["tip_estimate_rms_error_mm_before"] > 0.05
    assert r["tip_estimate_rms_error_mm_after"] == pytest.approx(
        r["tip_estimate_rms_error_mm_before"], rel=0.05
    )


def test_the_jig_refuses_a_bad_scenario_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nfbg_gain_error_sd = 0.9\n", encoding="utf-8")
    out = subprocess.run(
        [sys.executable, "-m", "firmware_sim.jig", "--config", str(bad), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and out.stderr.count("\n") == 1
    assert "plant.fbg_gain_error_sd" in out.stderr
