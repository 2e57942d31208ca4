#!/usr/bin/env python3
"""Closed-loop results: scenarios × controllers × seeds through ``hilctl simulate`` (lockstep).

Prints a Markdown table (final true tip, its reduction against ``none`` for the same seed,
mean seed error, force overshoot, command total variation, wall time) and writes JSON.

Usage: python tools/closed_loop_results.py [--seeds 5] [--jobs 2] [--out runs/closed_loop.json]
       [CONFIG ...]   (default: config/nominal.toml and config/sessions/{layered-tissue,
       mismatch-30pct}.toml)
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT = [
    "config/nominal.toml",
    "config/sessions/layered-tissue.toml",
    "config/sessions/mismatch-30pct.toml",
]
CONTROLLERS = ("none", "pid", "rl-apid")


def _run(job: tuple[str, str, int]) -> dict[str, Any]:
    from hilctl.config import load_config
    from hilctl.experiments.simulate import simulate

    path, controller, seed = job
    out = simulate(load_config(path), controller, seed)
    out["scenario"] = Path(path).stem
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="*", default=DEFAULT)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/closed_loop.json"))
    args = ap.parse_args()
    jobs = [(c, k, s) for c in args.configs for k in CONTROLLERS for s in range(args.seeds)]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(_run, jobs))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1, default=str), encoding="utf-8")
    base = {
        (r["scenario"], r["seed"]): r["tip_deflection_final_mm"]
        for r in results
        if r["controller"] == "none"
    }
    print(f"Closed loop, lockstep, {args.seeds} seeds (mean ± s.d.)\n")
    print(
        "| scenario | controller | final true tip (mm) | reduction vs none | mean seed error "
        "(mm) | force overshoot % | command TV (mm) | completed | wall (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for scen in dict.fromkeys(r["scenario"] for r in results):
        for ctl in CONTROLLERS:
            rs = [r for r in results if r["scenario"] == scen and r["controller"] == ctl]
            tip = np.array([r["tip_deflection_final_mm"] for r in rs])
            red = np.array(
                [
                    100 * (1 - abs(r["tip_deflection_final_mm"]) / abs(base[(scen, r["seed"])]))
                    for r in rs
                ]
            )
            seed_err = np.array([np.mean(r["seed_errors_mm"]) for r in rs])
            over = np.array([r["force_overshoot_pct"] for r in rs], dtype=float)
            tv = np.array([r["command_total_variation"] for r in rs], dtype=float)
            done = sum(r["state"] == "done" for r in rs)
            wall = np.mean([r["wall_s"] for r in rs])
            print(
                f"| {scen} | {ctl} | {tip.mean():+.3f} ± {tip.std(ddof=1):.3f} | "
                f"{red.mean():.1f} % (min {red.min():.1f}) | {seed_err.mean():.2f} ± "
                f"{seed_err.std(ddof=1):.2f} | {np.nanmean(over):.1f} | {np.nanmean(tv):.0f} "
                f"| {done}/{len(rs)} | {wall:.1f} |"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
