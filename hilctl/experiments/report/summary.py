"""A session's summary (summary.json): per group the final tip, the path RMS, the seed errors
(by seed depth too, the paper's Table 2), the reduction against ``none`` and the force's
figures; mean and standard error over the complete runs. Pure: from the runs as
:mod:`.runs` reads them."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hilctl.experiments.report.runs import (
    ESTIMATE,
    TRUTH,
    final_tip,
    has_truth,
    path_rms,
    seed_errors,
)


def _mean_se(values: list[float]) -> tuple[float, float]:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if a.size == 0:
        return math.nan, math.nan
    return float(a.mean()), float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else 0.0


def summarize(runs: list[dict[str, Any]], seed_depths: list[float]) -> dict[str, Any]:
    """The summary of ``runs`` (incomplete ones are listed, and left out of the figures)."""
    groups = list(dict.fromkeys(r["group"] for r in runs))
    done = [r for r in runs if r["complete"]]
    base = {r["repetition"]: final_tip(r) for r in done if r["controller"] == "none"}
    summary: dict[str, Any] = {
        "runs": len(runs),
        "complete_runs": len(done),
        "incomplete": [str(r["dir"].name) for r in runs if not r["complete"]],
        "groups": {},
    }
    for g in groups:
        rs = [r for r in done if r["group"] == g]
        truth = bool(rs) and all(has_truth(r) for r in rs)
        tips = [final_tip(r) for r in rs]
        errs = [seed_errors(r) for r in rs]
        per_seed = [_mean_se([e[k] for e in errs if len(e) > k]) for k in range(len(seed_depths))]
        all_errs = [v for e in errs for v in e]
        red = [
            100 * (1 - abs(final_tip(r)) / abs(base[r["repetition"]]))
            for r in rs
            if r["repetition"] in base and base[r["repetition"]]
        ]

        def mean_of(key: str, runs: list[dict[str, Any]] = rs) -> float:
            return _mean_se([r["result"].get(key, math.nan) for r in runs])[0]

        # The group's controller from any of its runs: a group none of whose runs completed
        # still has one.
        controller = next((r["controller"] for r in runs if r["group"] == g), None)
        summary["groups"][g] = {
            "controller": controller,
            "runs": len(rs),
            # What the tip and seed figures below are: the simulator's truth, or (a real
            # run) the FBG estimate. The truth-only keys are null for a real run.
            "tip_source": TRUTH if truth else ESTIMATE,
            "tip_final_mm_mean": _mean_se(tips)[0],
            "tip_final_mm_se": _mean_se(tips)[1],
            "tip_deflection_final_mm_mean": _mean_se(tips)[0] if truth else None,
            "tip_deflection_final_mm_se": _mean_se(tips)[1] if truth else None,
            "tip_estimate_final_mm_mean": mean_of("tip_estimate_final_mm"),
            "tip_path_rms_mm_mean": _mean_se([path_rms(r) for r in rs])[0],
            "tip_path_rms_mm_se": _mean_se([path_rms(r) for r in rs])[1],
            "reduction_vs_none_pct_mean": _mean_se(red)[0] if red else None,
            "seed_error_mm_mean": _mean_se(all_errs)[0],
            "seed_error_mm_se": _mean_se(all_errs)[1],
            "seed_error_mm_by_depth": [
                {"depth_mm": d, "mean": m, "se": s}
                for d, (m, s) in zip(seed_depths, per_seed, strict=True)
            ],
            "tip_estimate_rms_error_mm_mean": mean_of("tip_estimate_rms_error_mm")
            if truth
            else None,
            "force_overshoot_pct_mean": mean_of("force_overshoot_pct"),
            "command_total_variation_mean": mean_of("command_total_variation"),
        }
    return summary
