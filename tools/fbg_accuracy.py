#!/usr/bin/env python3
"""FBG tip-estimation accuracy against the finite-element needle (issue: FBG chain).

For the grating layout of a config (default config/nominal.toml): insertions to 80 mm with
K = 0.02–0.17 N/mm² and corrective forces 0, ±2, ±4 N from 5 to 60 mm; at depths 10–80 mm the
FE curvature at the gratings becomes wavelengths (optionally with noise and a temperature
step), which the decoder and the estimator turn back into a tip deflection. Prints the RMS
and max error (estimate − FE truth) per stiffness and overall.

Usage: python tools/fbg_accuracy.py [--config C] [--noise-pm 1] [--delta-t-k 15]
       [--force-error-n 0]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from firmware_sim.needle_fe import FENeedle, LayeredTissue
from hilctl.config import load_config
from hilctl.core.fbg import CurvatureDecoder, TipEstimator, wavelengths_nm
from hilctl.core.needle import ForceProfile, depth_grid
from hilctl.errors import HilctlError


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="config/nominal.toml")
    ap.add_argument("--noise-pm", type=float, default=0.0)
    ap.add_argument("--delta-t-k", type=float, default=0.0)
    ap.add_argument(
        "--force-error-n",
        type=float,
        default=0.0,
        help="error of the measured corrective force given to the estimator",
    )
    args = ap.parse_args()
    try:
        cfg = load_config(args.config)
    except HilctlError as err:
        print(f"fbg_accuracy: error: {err}", file=sys.stderr)
        return 2
    layout = cfg.fbg.layout()
    ei, l0, c2 = (
        cfg.needle.flexural_rigidity_n_mm2,
        cfg.geometry.guide_to_tissue_mm,
        cfg.geometry.guide_to_force_mm,
    )
    dec, est = CurvatureDecoder(layout), TipEstimator(layout, ei, l0, c2)
    pos = np.asarray(layout.grating_positions_from_tip_mm)
    rng = np.random.default_rng(0)
    print(
        f"noise {args.noise_pm} pm, temperature step {args.delta_t_k} K, force error "
        f"{args.force_error_n} N; layout {layout.shape[0]} fibres × {layout.shape[1]} "
        f"gratings at {pos.tolist()} mm from the tip"
    )
    print("| K (N/mm²) | states | tip RMS error (mm) | max |error| (mm) |")
    print("|---|---|---|---|")
    every = []
    for k in (0.02, 0.05, 0.1, 0.17):
        errs = []
        for force in (0.0, -2.0, -4.0, 2.0, 4.0):
            fe = FENeedle(ei, l0, c2, LayeredTissue.homogeneous(l0, k))
            profile, prev = ForceProfile(force, 5.0, 60.0), 0.0
            for d in depth_grid(80.0, 0.5):
                fe.step(l0 + d, profile.mean_over(prev, d), cfg.tissue.cutting_force_n)
                prev = d
                if d >= 10.0 and abs(d % 10.0) < 1e-9 and fe.solution is not None:
                    z = l0 + d - pos
                    kx = np.where(z > 0, fe.solution.curvature(np.clip(z, 0, None)), 0.0)
                    wl = wavelengths_nm(layout, kx, np.zeros_like(kx), 1e-5, args.delta_t_k)
                    wl = wl + rng.normal(0.0, args.noise_pm * 1e-3, wl.shape)
                    gx, gy, _ = dec.curvatures(wl)
                    tip = est.estimate(l0 + d, gx, gy, profile.at(d) + args.force_error_n)
                    errs.append(tip.tip_x_mm - fe.solution.tip_mm)
        e = np.asarray(errs)
        every += errs
        print(f"| {k} | {e.size} | {np.sqrt(np.mean(e**2)):.3f} | {np.abs(e).max():.3f} |")
    e = np.asarray(every)
    print(f"| all | {e.size} | {np.sqrt(np.mean(e**2)):.3f} | {np.abs(e).max():.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
