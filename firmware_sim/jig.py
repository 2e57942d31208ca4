"""``python -m firmware_sim.jig --config C --out DIR``: the calibration jig, emulated.

On the bench the lab bends the FBG needle in a jig to known uniform curvatures and records
the interrogator's frames: straight (at rest), then bent in +x, −x, +y and −y. This writes
those recordings for the scenario's needle *as built* (its ``[plant] fbg_*_error`` draws,
from ``--seed``, the same needle that ``hilctl simulate --seed`` and ``python -m
firmware_sim --seed`` insert), at room temperature (no drift, no gradient), with the
scenario's noise, as serial frame files that ``hilctl fbg calibrate`` reads::

    python -m firmware_sim.jig --config C --seed 0 --out jig/
    hilctl fbg calibrate jig/rest.bin --config C \\
        --curved jig/x+.bin 0.002 0 --curved jig/x-.bin -0.002 0 \\
        --curved jig/y+.bin 0 0.002 --curved jig/y-.bin 0 -0.002

and pastes the ``[fbg]`` it prints into the scenario. A uniform curvature cannot show
where a grating sits, so the jig calibrates the fibres' angles and gains (and λ₀), not the
gratings' positions; the temperature gradient appears only in the body.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from firmware_sim.config import load_scenario, sim_config
from firmware_sim.fbg_emulator import EmulatorParams, FbgEmulator, FbgErrors, NeedleFbg
from hilctl.config import HilctlConfig
from hilctl.errors import HilctlError

#: The jig's curvature (1/mm): a 500 mm radius, a few hundred pm at the gratings.
JIG_CURVATURE_PER_MM = 0.002
#: The jig's sets: file name → (κₓ, κ_y) as multiples of the curvature.
SETS = {"rest": (0, 0), "x+": (1, 0), "x-": (-1, 0), "y+": (0, 1), "y-": (0, -1)}


def record_jig(
    cfg: HilctlConfig,
    out: Path,
    seed: int = 0,
    frames: int = 200,
    curvature_per_mm: float = JIG_CURVATURE_PER_MM,
) -> dict[str, tuple[float, float]]:
    """Write one serial frame file per jig set into ``out``; returns {name: [κₓ, κ_y]}."""
    sim = sim_config(cfg)
    p, layout = sim.plant, cfg.fbg.layout()
    errors = FbgErrors(
        p.fbg_position_error_sd_mm,
        p.fbg_angle_error_sd_deg,
        p.fbg_gain_error_sd,
        p.fbg_temperature_gradient_k,
    )
    needle = NeedleFbg.draw(layout, errors, seed)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, tuple[float, float]] = {}
    for i, (name, (ax, ay)) in enumerate(SETS.items()):
        emu = FbgEmulator(
            layout,
            EmulatorParams(noise_pm=sim.scenario.fbg_noise_pm, drift_k=0.0),
            seed=seed + 100 + i,
            needle=needle,
        )
        kx = np.full(layout.shape[1], ax * curvature_per_mm)
        ky = np.full(layout.shape[1], ay * curvature_per_mm)
        data = b"".join(emu.encode(f) for k in range(frames) for f in emu.frames(k * 1e-3, kx, ky))
        (out / f"{name}.bin").write_bytes(data)
        written[name] = (float(kx[0]), float(ky[0]))
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="firmware_sim.jig", description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0, help="the needle (as firmware_sim --seed)")
    ap.add_argument("--frames", type=int, default=200, help="frames per set")
    args = ap.parse_args(argv)
    try:
        cfg, _ = load_scenario(args.config)
        sets = record_jig(cfg, Path(args.out), args.seed, args.frames)
    except (HilctlError, OSError) as err:
        print(f"firmware_sim.jig: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({"out": str(args.out), "sets": sets}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
