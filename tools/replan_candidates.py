#!/usr/bin/env python3
"""The replan at the limit: candidate changes measured against each patient's oracle.

Takes a finished run of the shipped robustness study (its patient files and oracles),
re-runs its first ``--patients`` patients with the replan as it is and with each
candidate (one ``[loop]`` or ``[identify]`` key changed), PID, the same seeds, and reports
per candidate the median gap to the oracle (|final tip| − |oracle's|), the share within
0.1 mm, and the force reference's TV (closing the gap must not raise it). For the replan
as shipped it also reports how well each replan foresaw the final tip, by depth: what the
oracle knows and the loop has to learn. Writes the "replan-candidates" section of
docs/results.md.

Usage: python tools/replan_candidates.py [STUDY_DIR] [--patients 16] [--jobs 2]
       (default: the newest runs/studies/robustness-*, as tools/population_results.py leaves it)
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.devtools.docs import generated_by, replace_section

ROOT = Path(__file__).resolve().parents[1]
#: name → the sections and keys it changes (the replan as shipped: none).
CANDIDATES: dict[str, dict[str, dict[str, Any]]] = {
    "as shipped": {},
    "the old bound, 0.95 × F_max fixed (`replan_bound`)": {
        "loop": {"replan_bound": "fixed", "replan_force_fraction": 0.95}
    },
    "1.0 × F_max fixed, no overshoot margin": {"loop": {"replan_bound": "fixed"}},
    "2 mm segments (`replan_segment_mm`)": {"loop": {"replan_segment_mm": 2.0}},
    "F_c prior 0.3 N (`prior_cutting_force_n`)": {"identify": {"prior_cutting_force_n": 0.3}},
    "final tip weight 1000 (`final_tip_weight`)": {"loop": {"final_tip_weight": 1000.0}},
}


#: Depths at which the replan's foresight of the final tip is reported (mm).
FORESIGHT_MM = (10.0, 20.0, 30.0, 40.0, 50.0, 58.0)


def _run(job: tuple[str, int, int, str]) -> tuple[int, str, float, float, list[float]]:
    from hilctl.config import load_config
    from hilctl.experiments.simulate import run_lockstep, with_overrides

    root, patient, seed, name = job
    cfg = load_config(Path(root) / "patients" / f"{patient:04d}.toml")
    cfg = with_overrides(cfg, can={"interface": "virtual"}, **CANDIDATES[name])
    run = run_lockstep(cfg, "pid", seed)
    out = run.figures
    final = float(out["tip_deflection_final_mm"])
    pipe = run.loop.pipeline if run.loop is not None else None
    said = pipe.replanner.predictions if pipe is not None else []
    # The last replan at or before each depth: how far its final tip was from the truth.
    errors = []
    for d in FORESIGHT_MM:
        before = [p for at, p in said if at <= d + 1e-9]
        errors.append(abs(before[-1] - final) if before else float("nan"))
    return patient, name, final, float(out["force_reference_tv_n"]), errors


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study_dir", type=Path, nargs="?")
    ap.add_argument("--patients", type=int, default=16)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "results.md")
    args = ap.parse_args()
    from hilctl.experiments.study import patient_seed

    if args.study_dir is None:
        found = sorted((ROOT / "runs" / "studies").glob("robustness-*/runs.jsonl"))
        if not found:
            ap.error("no finished study under runs/studies: run tools/population_results.py")
        args.study_dir = found[-1].parent
    study = json.loads((args.study_dir / "study.json").read_text(encoding="utf-8"))
    oracle: dict[int, float] = {}
    for line in (args.study_dir / "runs.jsonl").read_text(encoding="utf-8").splitlines():
        row: dict[str, Any] = json.loads(line)
        if row["arm"] == "oracle":
            oracle[int(row["patient"])] = float(row["final_tip_oracle_mm"])
    patients = sorted(oracle)[: args.patients]
    seed0 = int(study["study"]["seed"])
    jobs = [
        (str(args.study_dir), p, patient_seed(seed0, p), n) for p in patients for n in CANDIDATES
    ]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(_run, jobs))
    lines = [
        "## The replan at the limit: candidates against the oracle",
        "",
        generated_by(f"python tools/replan_candidates.py STUDY_DIR --patients {len(patients)}")
        + f" The shipped study's first {len(patients)} patients, replan with PID, the same "
        "seeds; each candidate changes one or two keys. Gap: |final tip| − |the patient's "
        "oracle's|.",
        "",
        "| candidate | gap p50 (mm) | within 0.1 mm | force reference TV p50 (N) |",
        "|---|---|---|---|",
    ]
    for name in CANDIDATES:
        gap = [abs(t) - abs(oracle[p]) for p, n, t, _, _ in results if n == name]
        tv = [v for _, n, _, v, _ in results if n == name]
        lines.append(
            f"| {name} | {np.median(gap):.3f} | {100 * np.mean(np.asarray(gap) <= 0.1):.0f} % "
            f"| {np.median(tv):.1f} |"
        )
    shipped = np.array([e for _, n, _, _, e in results if n == "as shipped"], dtype=float)
    shipped_gap = np.array(
        [abs(t) - abs(oracle[p]) for p, n, t, _, _ in results if n == "as shipped"]
    )
    lines += [
        "",
        "What the replan foresaw, as shipped: |the final tip a replan predicted − the final "
        "tip the run reached|, from the last replan at or before each depth (median over "
        f"the patients; the median gap to the oracle is {np.median(shipped_gap):.3f} mm). The "
        "oracle knows the plant from the start; the replan's model learns the bevel force "
        "and has no stiffening or relaxation, so what it foresees early it gets wrong, and "
        "what it learns late it has no force left to act on (d_l2 = 60 mm).",
        "",
        "| depth (mm) | " + " | ".join(f"{d:g}" for d in FORESIGHT_MM) + " |",
        "|---|" + "---|" * len(FORESIGHT_MM),
        "| prediction error p50 (mm) | "
        + " | ".join(f"{np.nanmedian(shipped[:, i]):.3f}" for i in range(len(FORESIGHT_MM)))
        + " |",
    ]
    text = "\n".join(lines) + "\n"
    replace_section(args.doc, "replan-candidates", text, "# Closed-loop results")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
