#!/usr/bin/env python3
"""Closed-loop results: scenarios × strategies × controllers × seeds through ``hilctl
simulate`` (lockstep), and the FBG calibration's effect on an uncalibrated needle.

Writes docs/results.md (and prints it):
- per scenario, ``none`` and each strategy ("replan", "paper") with PID and RL-APID: the
  final true tip, its reduction against ``none`` for the same seed, the path RMS (the true
  tip's distance from the desired line over the whole insertion), the mean seed error, the
  cycles whose F* a removal rule zeroed, the force overshoot and the command total variation;
- for two needles as built (``NEEDLES``), replan and RL-APID, the runs with the nominal
  [fbg] and with the one that the emulated jig and ``hilctl fbg calibrate`` give for each
  seed's needle.
The runs go to ``--out`` as JSON.

Usage: python tools/closed_loop_results.py [--seeds 5] [--jobs 2] [--out runs/closed_loop.json]
       [--doc docs/results.md] [CONFIG ...]   (default: the six scenarios below)
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.devtools.docs import generated_by, replace_section

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = [
    "config/scenarios/nominal.toml",
    "config/scenarios/layered-tissue.toml",
    "config/scenarios/mismatch-30pct.toml",
    "config/scenarios/mismatch-minus-30pct.toml",
    "config/scenarios/mismatch-mixed.toml",
    "config/scenarios/physics-moderate.toml",
]
STRATEGIES = ("replan", "paper")
CONTROLLERS = ("pid", "rl-apid")
#: The needles calibrated: (label, scenario, [plant] overrides), replan and RL-APID.
NEEDLES = (
    ("physics-moderate, every error", "config/scenarios/physics-moderate.toml", {}),
    (
        "nominal, fibres 3° and gains 5 % off",
        "config/scenarios/nominal.toml",
        {"fbg_angle_error_sd_deg": 3.0, "fbg_gain_error_sd": 0.05},
    ),
)

Job = tuple[str, str, str, int, bool, str, dict[str, float]]


def _run(job: Job) -> dict[str, Any]:
    from firmware_sim.config import load_scenario
    from hilctl.devtools.calibration import calibrated
    from hilctl.experiments.simulate import simulate, with_overrides

    path, strategy, controller, seed, calibrate, needle, plant = job
    cfg = with_overrides(load_scenario(ROOT / path)[0], loop={"strategy": strategy}, plant=plant)
    if calibrate:
        cfg = calibrated(cfg, seed)
    out = simulate(cfg, controller, seed)
    out.update(scenario=Path(path).stem, strategy=strategy, calibrated=calibrate, needle=needle)
    return out


def _nanmean(x: np.ndarray) -> float:
    """The mean of the finite values (a run without a reference jump has none), or NaN."""
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def _row(label: str, rs: list[dict[str, Any]], base: dict[tuple[str, int], float]) -> str:
    tip = np.array([r["tip_deflection_final_mm"] for r in rs])
    red = np.array(
        [
            100 * (1 - abs(r["tip_deflection_final_mm"]) / abs(base[(r["scenario"], r["seed"])]))
            for r in rs
        ]
    )
    path = np.array([r["tip_path_rms_mm"] for r in rs])
    seed_err = np.array([np.mean(r["seed_errors_mm"]) for r in rs])
    removed = np.mean([r["force_removals"] for r in rs])
    over = np.array([r["force_overshoot_pct"] for r in rs], dtype=float)
    jump = np.array([r["force_overshoot_jump_pct"] for r in rs], dtype=float)
    tv = np.array([r["command_total_variation"] for r in rs], dtype=float)
    done = sum(r["state"] == "done" for r in rs)
    return (
        f"| {label} | {tip.mean():+.3f} ± {tip.std(ddof=1):.3f} | "
        f"{red.mean():.1f} % (min {red.min():.1f}) | {path.mean():.2f} ± {path.std(ddof=1):.2f} "
        f"| {seed_err.mean():.2f} ± {seed_err.std(ddof=1):.2f} | {removed:.0f} | "
        f"{np.nanmean(over):.1f} | {_nanmean(jump):.1f} | {np.nanmean(tv):.0f} | "
        f"{done}/{len(rs)} |"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="*", default=DEFAULT)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/closed_loop.json"))
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "results.md")
    args = ap.parse_args()
    seeds = range(args.seeds)
    jobs: list[Job] = [(c, "replan", "none", s, False, "", {}) for c in args.configs for s in seeds]
    jobs += [
        (c, st, k, s, False, "", {})
        for c in args.configs
        for st in STRATEGIES
        for k in CONTROLLERS
        for s in seeds
    ]
    jobs += [
        (path, "replan", "rl-apid", s, cal, label, plant)
        for label, path, plant in NEEDLES
        for cal in (False, True)
        for s in seeds
    ]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(_run, jobs))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1, default=str), encoding="utf-8")
    base = {
        (r["scenario"], r["seed"]): r["tip_deflection_final_mm"]
        for r in results
        if r["controller"] == "none"
    }
    header = (
        "| run | final true tip (mm) | reduction vs none | path RMS (mm) | mean seed error (mm) "
        "| F* removed (cycles) | force overshoot % | at jumps % | command TV (mm) | completed |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [
        "# Closed-loop results",
        "",
        generated_by(f"python tools/closed_loop_results.py --seeds {args.seeds}")
        + " Lockstep simulation against "
        "firmware_sim through the real CAN code path: 80 mm at 5 mm/s and 1 kHz, seeds at "
        "16/32/48/64/80 mm, seeds 0…N−1 of each scenario. Mean ± s.d. over the seeds.",
        "",
        "- *reduction*: the final true tip against `none` for the same seed (mean, and the "
        "worst seed);",
        "- *path RMS*: the true tip's distance from the desired line over the whole insertion, "
        "which the final tip hides;",
        "- *F\\* removed*: cycles whose F\\* a removal rule zeroed before d_l2 (over F_max, or "
        "not finite);",
        "- *at jumps*: the overshoot at the reference's jumps on the force low-passed at "
        "20 Hz (docs/design.md).",
        "",
        "The strategies (docs/design.md): *replan* is the default, a shrinking-horizon MPC "
        "every 2 mm on the online bevel-force estimate; *paper* is the paper's loop (Eq 18–19), "
        "F\\* each cycle toward the preoperative plan 0.5 mm ahead.",
        "",
    ]
    for scen in dict.fromkeys(Path(c).stem for c in args.configs):
        rows = [r for r in results if r["scenario"] == scen and not r["needle"]]
        lines += [f"## {scen}", "", header]
        lines.append(_row("none", [r for r in rows if r["controller"] == "none"], base))
        for st in STRATEGIES:
            for k in CONTROLLERS:
                rs = [r for r in rows if r["strategy"] == st and r["controller"] == k]
                lines.append(_row(f"{st}, {k}", rs, base))
        lines.append("")
    lines += [
        "## FBG calibration (replan, RL-APID)",
        "",
        "Each seed's needle as built, uncalibrated (the nominal [fbg]) and after `python -m "
        "firmware_sim.jig` and `hilctl fbg calibrate` (its λ₀ and per-grating matrix). The "
        "jig's uniform curvature calibrates the fibres' angles and gains; it cannot show "
        "where a grating sits, and the temperature gradient appears only in the body.",
        "",
        "| needle | [fbg] | tip estimate RMS error (mm) | final true tip (mm) | path RMS (mm) | "
        "mean seed error (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for label, _, _ in NEEDLES:
        for cal, name in ((False, "nominal (uncalibrated)"), (True, "calibrated")):
            rs = [r for r in results if r["needle"] == label and r["calibrated"] == cal]
            if not rs:
                continue
            est = np.array([r["tip_estimate_rms_error_mm"] for r in rs])
            tip = np.array([r["tip_deflection_final_mm"] for r in rs])
            path = np.array([r["tip_path_rms_mm"] for r in rs])
            seed_err = np.array([np.mean(r["seed_errors_mm"]) for r in rs])
            lines.append(
                f"| {label} | {name} | {est.mean():.3f} ± {est.std(ddof=1):.3f} | "
                f"{tip.mean():+.3f} ± {tip.std(ddof=1):.3f} | {path.mean():.2f} | "
                f"{seed_err.mean():.2f} |"
            )
    lines.append("")
    lines += [
        "What gives these figures, why the paper's strategy loses where it does, and what was "
        "tried and dropped: [design.md](design.md).",
        "",
    ]

    text = "\n".join(lines[2:])  # the title is the file's
    replace_section(args.doc, "closed-loop", text, title="# Closed-loop results")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
