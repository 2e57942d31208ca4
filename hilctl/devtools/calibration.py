"""The lab's FBG calibration against a needle as built (issue 14): the emulated jig's frames
(:mod:`firmware_sim.jig`) into ``hilctl fbg calibrate``, and the tip estimate's error with
the nominal ``[fbg]`` against the calibrated one, on the same needle and track."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from firmware_sim.jig import record_jig
from hilctl.config import HilctlConfig
from hilctl.experiments.fbg_tools import calibrate
from hilctl.experiments.simulate import simulate, with_overrides


def calibrated(cfg: HilctlConfig, seed: int, work: Path | None = None) -> HilctlConfig:
    """``cfg`` with the ``[fbg]`` that ``hilctl fbg calibrate`` gives from the jig's frames
    of needle ``seed`` (λ₀ and the per-grating matrix)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(work or tmp)
        sets = record_jig(cfg, out, seed)
        curved = [(str(out / f"{n}.bin"), *k) for n, k in sets.items() if n != "rest"]
        cal = calibrate(cfg, out / "rest.bin", curved)
    return with_overrides(
        cfg,
        fbg={
            "center_wavelengths_nm": cal["center_wavelengths_nm"],
            "calibration_per_mm": cal["calibration_per_mm"],
        },
    )


def before_and_after(cfg: HilctlConfig, seed: int, controller: str = "rl-apid") -> dict[str, Any]:
    """One insertion with the nominal [fbg] and one with the calibrated, same seed."""
    keys = (
        "tip_estimate_rms_error_mm",
        "tip_deflection_final_mm",
        "tip_path_rms_mm",
        "seed_error_mean_mm",
    )
    before = simulate(cfg, controller, seed)
    after = simulate(calibrated(cfg, seed), controller, seed)
    return {
        "seed": seed,
        **{f"{k}_before": before[k] for k in keys},
        **{f"{k}_after": after[k] for k in keys},
    }
