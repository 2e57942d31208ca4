#!/usr/bin/env python3
"""RL-APID as the paper derives it, against its variants: the actor's gradient (the paper's
whole chain rule, or without γ ∂V(t+1)/∂y(t+1)), the scale of the state's Δy and Δ²y (at
5 × the load cell's noise, as shipped, or near the noise), the learner off, and PID.

Every shipped scenario, the replan strategy, seeds 0…N−1, ``hilctl simulate`` in lockstep.
Per variant the force overshoot at the reference's jumps (the force low-passed at 20 Hz,
docs/design.md), the raw peak and the command's total variation: the paper claims less
overshoot and a smoother command than the fixed PID. Writes the "rl-apid-variants" section
of docs/results.md.

Usage: python tools/rl_apid_variants.py [--seeds 5] [--jobs 2] [--doc docs/results.md]
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.devtools.docs import generated_by, replace_section

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = (
    "nominal",
    "layered-tissue",
    "mismatch-30pct",
    "mismatch-minus-30pct",
    "mismatch-mixed",
    "physics-moderate",
)
NEAR_NOISE = {"rate_scale_n": 0.05, "accel_scale_n": 0.05}
SHIPPED = "RL-APID as shipped: the paper's chain rule, state at 5 × noise"
#: label → (controller, [rl_apid] keys changed from the shipped ones).
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "PID (SIMC)": ("pid", {}),
    SHIPPED: ("rl-apid", {}),
    "without γ ∂V(t+1)/∂y(t+1), state at 5 × noise": ("rl-apid", {"actor_gradient": "semi"}),
    "the paper's chain rule, state near the noise (0.05 N)": ("rl-apid", NEAR_NOISE),
    "without γ ∂V/∂y, state near the noise (the old RL-APID)": (
        "rl-apid",
        {"actor_gradient": "semi", **NEAR_NOISE},
    ),
    "the paper's chain rule, state at 0.2 N": (
        "rl-apid",
        {"rate_scale_n": 0.2, "accel_scale_n": 0.2},
    ),
    "the paper's chain rule, state at 0.3 N": (
        "rl-apid",
        {"rate_scale_n": 0.3, "accel_scale_n": 0.3},
    ),
    "the learner off (α_w = 0)": ("rl-apid", {"alpha_w": 0.0}),
}
FIGURES = ("force_overshoot_jump_pct", "force_overshoot_pct", "command_total_variation")


def _run(job: tuple[str, str, int]) -> tuple[str, str, int, list[float]]:
    from hilctl.config import load_config
    from hilctl.experiments.simulate import simulate, with_overrides

    scenario, label, seed = job
    controller, keys = VARIANTS[label]
    cfg = load_config(ROOT / "config" / "scenarios" / f"{scenario}.toml")
    cfg = with_overrides(cfg, can={"interface": "virtual"}, rl_apid=keys)
    out = simulate(cfg, controller, seed)
    return scenario, label, seed, [float(out[k]) for k in FIGURES]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "results.md")
    args = ap.parse_args()
    jobs = [(s, v, k) for s in SCENARIOS for v in VARIANTS for k in range(args.seeds)]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(_run, jobs))
    got: dict[tuple[str, str], np.ndarray] = {
        (s, v): np.array([r[3] for r in results if r[0] == s and r[1] == v])
        for s in SCENARIOS
        for v in VARIANTS
    }
    lines = [
        "## RL-APID as the paper derives it, and its variants",
        "",
        generated_by(f"python tools/rl_apid_variants.py --seeds {args.seeds}")
        + f" Every shipped scenario, replan strategy, seeds 0…{args.seeds - 1}. Per scenario "
        "the mean over the seeds of the overshoot at the reference's jumps (%, the force "
        "low-passed at 20 Hz), then in the last columns the median over the scenarios of "
        "that, of the raw peak overshoot (%) and of the command's total variation (mm).",
        "",
        "| variant | " + " | ".join(SCENARIOS) + " | at jumps p50 | peak p50 | command TV p50 |",
        "|---|" + "---|" * (len(SCENARIOS) + 3),
    ]
    for v in VARIANTS:
        per = np.array([got[s, v].mean(axis=0) for s in SCENARIOS])  # scenario × figure
        cells = [f"{x:.1f}" for x in per[:, 0]]
        med = np.median(per, axis=0)
        lines.append(
            f"| {v} | " + " | ".join(cells) + f" | {med[0]:.1f} | {med[1]:.1f} | {med[2]:.0f} |"
        )
    pid = np.median([got[s, "PID (SIMC)"].mean(axis=0) for s in SCENARIOS], axis=0)
    ours = np.median([got[s, SHIPPED].mean(axis=0) for s in SCENARIOS], axis=0)
    lines += [
        "",
        f"RL-APID as shipped against PID, medians over the scenarios: {ours[0]:.1f} against "
        f"{pid[0]:.1f} % at the jumps ({'at or below' if ours[0] <= pid[0] else 'above'} "
        f"PID's), command TV {ours[2]:.0f} against {pid[2]:.0f} mm "
        f"({'below' if ours[2] < pid[2] else 'not below'} PID's).",
    ]
    text = "\n".join(lines) + "\n"
    replace_section(args.doc, "rl-apid-variants", text, "# Closed-loop results")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
