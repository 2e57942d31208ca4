#!/usr/bin/env python3
"""Why the paper's strategy wins or loses against the replan: measured variants.

The paper's loop (``[loop] strategy = "paper"``) aims the reverse model at the
preoperative plan one look-ahead on and zeroes an F* above F_max (the removal rule, Eq 19).
This runs it on four scenarios of docs/results.md as it is, with longer look-aheads, and
with F* *clipped* at ±F_max instead of zeroed (an experiment: the clip is patched in here,
it is not a product option); and the replan with a weight on the whole path (``[loop]
path_weight_per_mm``, the paper's R). RL-APID, seeds 0…N−1. Writes docs/paper-strategy.md.

Usage: python tools/paper_strategy.py [--seeds 3] [--jobs 2] [--doc docs/paper-strategy.md]
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.devtools.docs import generated_by

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = [
    "config/scenarios/nominal.toml",
    "config/scenarios/layered-tissue.toml",
    "config/scenarios/mismatch-30pct.toml",
    "config/scenarios/mismatch-minus-30pct.toml",
]
#: (label, strategy, look-ahead mm, clip F* instead of removing it, replan path weight /mm)
VARIANTS = [
    ("replan (default)", "replan", 0.5, False, 0.0),
    ("replan, path weight 0.5/mm", "replan", 0.5, False, 0.5),
    ("replan, path weight 5/mm", "replan", 0.5, False, 5.0),
    ("paper", "paper", 0.5, False, 0.0),
    ("paper, look-ahead 2 mm", "paper", 2.0, False, 0.0),
    ("paper, look-ahead 5 mm", "paper", 5.0, False, 0.0),
    ("paper, F* clipped at F_max", "paper", 0.5, True, 0.0),
]


def _run(job: tuple[str, str, str, float, bool, float, int]) -> dict[str, Any]:
    import math

    from firmware_sim.config import load_scenario
    from hilctl.core import reverse
    from hilctl.experiments.simulate import simulate, with_overrides

    path, label, strategy, lookahead, clip, path_weight, seed = job
    if clip:
        rules = reverse.RemovalRules

        def clipped(self: Any, force_n: float, depth_mm: float) -> tuple[float, Any]:
            if not math.isfinite(force_n):
                return 0.0, reverse.Removal.NOT_FINITE
            if depth_mm > self.force_stop_depth_mm:
                return 0.0, reverse.Removal.PAST_STOP_DEPTH
            return min(max(force_n, -self.max_force_n), self.max_force_n), reverse.Removal.NONE

        rules.apply = clipped  # type: ignore[method-assign]
    cfg = with_overrides(
        load_scenario(ROOT / path)[0],
        loop={"strategy": strategy, "lookahead_mm": lookahead, "path_weight_per_mm": path_weight},
    )
    out = simulate(cfg, "rl-apid", seed)
    out.update(scenario=Path(path).stem, variant=label)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "paper-strategy.md")
    args = ap.parse_args()
    jobs = [
        (c, label, st, la, clip, w, s)
        for c in SCENARIOS
        for label, st, la, clip, w in VARIANTS
        for s in range(args.seeds)
    ]
    # One process per run: the clip patches the removal rule of the process it runs in.
    with ProcessPoolExecutor(max_workers=args.jobs, max_tasks_per_child=1) as pool:
        results = list(pool.map(_run, jobs))
    lines = [
        "# The paper's strategy, measured",
        "",
        generated_by(f"python tools/paper_strategy.py --seeds {args.seeds}")
        + " RL-APID, lockstep, 80 mm, seeds "
        "0…N−1; mean over the seeds. *track RMS*: the true tip against the preoperative plan; "
        "*path RMS*: against the desired line; *F\\* removed*: cycles whose F\\* the removal "
        "rule zeroed before d_l2. The clipped variant is an experiment, not an option.",
        "",
        "| scenario | variant | final true tip (mm) | path RMS (mm) | track RMS (mm) | "
        "mean seed error (mm) | F* removed (cycles) | command TV (mm) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for scen in dict.fromkeys(Path(c).stem for c in SCENARIOS):
        for label, *_ in VARIANTS:
            rs = [r for r in results if r["scenario"] == scen and r["variant"] == label]

            def mean(key: str, rs: list[dict[str, Any]] = rs) -> float:
                return float(np.mean([r[key] for r in rs]))

            lines.append(
                f"| {scen} | {label} | {mean('tip_deflection_final_mm'):+.3f} | "
                f"{mean('tip_path_rms_mm'):.2f} | {mean('tip_tracking_rms_mm'):.2f} | "
                f"{mean('seed_error_mean_mm'):.2f} | {mean('force_removals'):.0f} | "
                f"{mean('command_total_variation'):.0f} |"
            )
    lines += ["", 'What this shows: [design.md](design.md), "The paper\'s strategy".', ""]
    text = "\n".join(lines)
    args.doc.write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
