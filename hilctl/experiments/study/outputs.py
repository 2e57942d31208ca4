"""A study's outputs from its finished runs: ``results.csv`` (one row per patient × arm,
the drawn values included, the reduction against the patient's own baseline),
``summary.json`` (per arm the percentiles and fractions the goals are stated in) and the
report (:mod:`.report`)."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.experiments.study.patients import draw_patient
from hilctl.experiments.study.report import write_study_report
from hilctl.experiments.study.schema import BASELINE, ORACLE, Study
from hilctl.jsonout import write_json

#: A run's figures as its worker gave them (runs.jsonl).
RUN_KEYS = (
    "seed_error_mean_mm",
    "path_rms_mm",
    "force_overshoot_pct",
    "force_overshoot_jump_pct",
    "force_settling_ms",
    "force_iae_n_s",
    "command_tv_mm",
    "force_reference_tv_n",
    "state",
    "stop_reason",
    "force_at_bound_pct",
    "tip_estimate_rms_error_mm",
    "final_tip_predicted_mm",
)
#: results.csv's columns after the patient's drawn values: the final tip, then what is
#: made here against the baseline and the oracle, then the run's own figures.
CSV_TAIL = (
    "final_tip_mm",
    "final_tip_none_mm",
    "reduction_pct",
    "final_tip_oracle_mm",
    "reduction_oracle_pct",
    "efficiency_pct",
    "gap_to_oracle_mm",
    "reduction_oracle_1p5x_pct",
    "reduction_oracle_full_depth_pct",
    *RUN_KEYS,
)


def rows(study: Study, done: dict[tuple[int, str], dict[str, Any]]) -> list[dict[str, Any]]:
    """results.csv's rows, patient by patient, the baseline first; reduction against the
    patient's own baseline, and (with the oracle) the patient's limit beside each run: the
    oracle's reduction against the same baseline, the run's efficiency (its reduction over
    the oracle's) and its gap (|final tip| − |the oracle's final tip|, mm)."""
    arms = {BASELINE: ("replan", BASELINE)} | {
        a.name: (a.strategy, a.controller) for a in study.file.arms
    }
    out = []
    for patient in range(study.file.study.patients):
        drawn = draw_patient(study, patient)
        none = done.get((patient, BASELINE), {}).get("final_tip_mm", math.nan)
        oracle = done.get((patient, ORACLE), {})

        def reduction(tip: float, none: float = none) -> float:
            if not none or not math.isfinite(none):
                return math.nan
            return 100.0 * (1.0 - abs(tip) / abs(none))

        best = oracle.get("final_tip_oracle_mm", math.nan)
        limit = {
            "final_tip_oracle_mm": best,
            "reduction_oracle_pct": reduction(best),
            "reduction_oracle_1p5x_pct": reduction(
                oracle.get("final_tip_oracle_1p5x_mm", math.nan)
            ),
            "reduction_oracle_full_depth_pct": reduction(
                oracle.get("final_tip_oracle_full_depth_mm", math.nan)
            ),
        }
        for arm, (strategy, controller) in arms.items():
            run = done.get((patient, arm))
            if run is None:
                continue
            tip = run["final_tip_mm"]
            red = reduction(tip)
            best_red = limit["reduction_oracle_pct"]
            out.append(
                {
                    "patient": patient,
                    "arm": arm,
                    "strategy": strategy,
                    "controller": controller,
                    **drawn,
                    "final_tip_mm": tip,
                    "final_tip_none_mm": none,
                    "reduction_pct": red,
                    **limit,
                    "efficiency_pct": 100.0 * red / best_red if best_red > 0 else math.nan,
                    "gap_to_oracle_mm": abs(tip) - abs(best),
                    # A run finished by an older hilctl (a resumed study) may lack a
                    # figure added since: NaN, as a run that could not give it.
                    **{k: run.get(k, math.nan) for k in RUN_KEYS},
                }
            )
    return out


def write_outputs(
    study: Study,
    root: Path,
    done: dict[tuple[int, str], dict[str, Any]],
    workers: int,
    wall_s: float,
    runs_now: int,
) -> dict[str, Any]:
    """results.csv, summary.json and report.md (with its plots) from the finished runs."""
    table = rows(study, done)
    columns = ["patient", "arm", "strategy", "controller", *study.keys, *CSV_TAIL]
    with (root / "results.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in table:
            w.writerow({k: _cell(v) for k, v in r.items()})
    summary = _summary(study, table, done, workers, wall_s, runs_now)
    write_json(root / "summary.json", summary)
    write_study_report(study, root, table, summary)
    return summary


def _cell(value: Any) -> Any:
    """A CSV cell: a drawn list or table (a choice of layers) as JSON."""
    return json.dumps(value) if isinstance(value, list | dict) else value


def _pct(values: list[float], q: float) -> float | None:
    v = [x for x in values if isinstance(x, int | float) and math.isfinite(x)]
    return float(np.percentile(v, q)) if v else None


def _fraction(values: list[float], test: Callable[[float], bool]) -> float | None:
    v = [x for x in values if isinstance(x, int | float) and math.isfinite(x)]
    return float(np.mean([test(x) for x in v])) if v else None


def _summary(
    study: Study,
    table: list[dict[str, Any]],
    done: dict[tuple[int, str], dict[str, Any]],
    workers: int,
    wall_s: float,
    runs_now: int,
) -> dict[str, Any]:
    def arm_summary(name: str, strategy: str, controller: str) -> dict[str, Any]:
        rs = [r for r in table if r["arm"] == name]
        complete = [r for r in rs if r["state"] == "done"]
        red = [r["reduction_pct"] for r in complete]
        seeds = [r["seed_error_mean_mm"] for r in complete]
        path = [r["path_rms_mm"] for r in complete]
        efficiency = [r["efficiency_pct"] for r in complete]
        gap = [r["gap_to_oracle_mm"] for r in complete]
        return {
            "name": name,
            "strategy": strategy,
            "controller": controller,
            "runs_complete": len(complete),
            "reduction_pct_p5": _pct(red, 5),
            "reduction_pct_p50": _pct(red, 50),
            "fraction_reduction_ge_90": _fraction(red, lambda x: x >= 90.0),
            "seed_error_mean_mm_p50": _pct(seeds, 50),
            "seed_error_mean_mm_p95": _pct(seeds, 95),
            "fraction_seed_error_le_1": _fraction(seeds, lambda x: x <= 1.0),
            "path_rms_mm_p50": _pct(path, 50),
            "path_rms_mm_p95": _pct(path, 95),
            "force_overshoot_pct_p50": _pct([r["force_overshoot_pct"] for r in complete], 50),
            "force_overshoot_jump_pct_p50": _pct(
                [r["force_overshoot_jump_pct"] for r in complete], 50
            ),
            "force_settling_ms_p50": _pct([r["force_settling_ms"] for r in complete], 50),
            "force_iae_n_s_p50": _pct([r["force_iae_n_s"] for r in complete], 50),
            "command_tv_mm_p50": _pct([r["command_tv_mm"] for r in complete], 50),
            "force_reference_tv_n_p50": _pct([r["force_reference_tv_n"] for r in complete], 50),
            "efficiency_pct_p5": _pct(efficiency, 5),
            "efficiency_pct_p50": _pct(efficiency, 50),
            "fraction_within_0p1mm_of_oracle": _fraction(gap, lambda x: x <= 0.1),
        }

    oracle = {r["patient"]: r["reduction_oracle_pct"] for r in table if r["arm"] == BASELINE}
    oracle_tv = [
        run.get("force_reference_tv_n", math.nan) for (_, arm), run in done.items() if arm == ORACLE
    ]
    return {
        "patients": study.file.study.patients,
        "fraction_90pct_reachable": _fraction(list(oracle.values()), lambda x: x >= 90.0),
        "oracle_reduction_pct_p5": _pct(list(oracle.values()), 5),
        "oracle_force_reference_tv_n_p50": _pct(oracle_tv, 50),
        "workers": workers,
        "wall_s": wall_s,
        "patient_runs_per_min": runs_now / wall_s * 60.0 if wall_s > 0 and runs_now else None,
        "arms": [
            {**arm_summary(a.name, a.strategy, a.controller), "overrides": dict(a.overrides)}
            for a in study.file.arms
        ],
        "baseline": arm_summary(BASELINE, "replan", BASELINE),
    }
