#!/usr/bin/env python3
"""The population study and its throughput, measured: writes the "population" section of
docs/results.md.

1. Runs the shipped robustness study (``hilctl study run config/studies/robustness.toml``,
   ``--workers``) and reads its summary: per arm the goals (≥ 95 % of patients with ≥ 90 %
   reduction, ≥ 95 % with a mean seed error ≤ 1 mm, path RMS p50 ≤ half the uncorrected
   one), RL-APID against PID, and what limits the patients that miss: the force at the
   replan's bound, the tip estimate's error, the model's error (the last replan's
   prediction of the final tip against the truth).
2. Throughput: the same study cut to ``--throughput-patients`` patients with ``--workers 1``,
   ``--workers 2`` and through a real ``dask scheduler`` with two ``dask worker`` processes
   on 127.0.0.1, one after the other.

Usage: python tools/population_results.py [--study config/studies/robustness.toml]
       [--workers 2] [--throughput-patients 10] [--out runs/studies] [--skip-study DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.devtools.docs import generated_by, replace_section

ROOT = Path(__file__).resolve().parents[1]


def _rows(root: Path) -> list[dict[str, Any]]:
    with (root / "results.csv").open(encoding="utf-8") as f:
        out = []
        for r in csv.DictReader(f):
            for k, v in r.items():
                with contextlib.suppress(TypeError, ValueError):
                    r[k] = float(v)  # type: ignore[assignment]
            out.append(r)
        return out


def _study(path: Path, out: Path, *extra: str) -> Path:
    """``hilctl study run`` in its own process; returns the study directory."""
    before = set(out.glob("*")) if out.exists() else set()
    subprocess.run(
        [sys.executable, "-m", "hilctl", "study", "run", str(path), "--out", str(out), *extra],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    (root,) = set(out.glob("*")) - before
    return root


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _through_scheduler(path: Path, out: Path) -> Path:
    dask = str(Path(sys.executable).parent / "dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    procs = [
        subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            **quiet,  # type: ignore[arg-type]
        )
    ]
    time.sleep(1.0)
    procs += [
        subprocess.Popen(
            [dask, "worker", address, "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"],
            **quiet,  # type: ignore[arg-type]
        )
        for _ in range(2)
    ]
    try:
        from dask.distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        return _study(path, out, "--scheduler", address)
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(timeout=30)


def _throughput(study: Path, patients: int, small_patients: int) -> dict[str, float]:
    """Patient runs per minute: --workers 1, --workers 2, a scheduler with two workers."""
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        small = Path(tmp) / study.name
        text = study.read_text(encoding="utf-8")
        text = text.replace(f"patients = {patients}", f"patients = {small_patients}")
        scenario = (study.parent / _scenario_of(text)).resolve()
        small.write_text(text.replace(_scenario_of(text), str(scenario)), encoding="utf-8")
        for label, extra in (
            ("--workers 1", ["--workers", "1"]),
            ("--workers 2", ["--workers", "2"]),
        ):
            d = _study(small, Path(tmp) / "out", *extra)
            out[label] = json.loads((d / "summary.json").read_text())["patient_runs_per_min"]
            shutil.rmtree(d)
        d = _through_scheduler(small, Path(tmp) / "out")
        out["scheduler + 2 workers"] = json.loads((d / "summary.json").read_text())[
            "patient_runs_per_min"
        ]
    return out


def _rerun(job: tuple[Path, str, str, int, float]) -> float:
    from hilctl.config import load_config
    from hilctl.experiments.simulate import simulate, with_overrides

    path, strategy, controller, seed, factor = job
    cfg = with_overrides(load_config(path), loop={"strategy": strategy})
    cfg = with_overrides(cfg, plan={"max_force_n": cfg.plan.max_force_n * factor})
    return float(simulate(cfg, controller, seed)["tip_deflection_final_mm"])


def _more_force(
    root: Path, rows: list[dict[str, Any]], summary: dict[str, Any], factor: float
) -> dict[str, Any]:
    """The force bound as a limit, measured: the best arm's 10 worst patients again with
    F_max × ``factor`` (the plan and the replan's bound with it), same seeds."""
    from concurrent.futures import ProcessPoolExecutor

    from hilctl.experiments.study import patient_seed

    best = max(summary["arms"], key=lambda a: a["fraction_reduction_ge_90"] or 0.0)
    study = json.loads((root / "study.json").read_text(encoding="utf-8"))
    worst = sorted((r for r in rows if r["arm"] == best["name"]), key=lambda r: r["reduction_pct"])[
        :10
    ]
    jobs = [
        (
            root / "patients" / f"{int(r['patient']):04d}.toml",
            best["strategy"],
            best["controller"],
            patient_seed(study["study"]["seed"], int(r["patient"])),
            factor,
        )
        for r in worst
    ]
    with ProcessPoolExecutor(max_workers=2) as pool:
        tips = list(pool.map(_rerun, jobs))
    before = [r["reduction_pct"] for r in worst]
    after = [
        100 * (1 - abs(t) / abs(r["final_tip_none_mm"])) for t, r in zip(tips, worst, strict=True)
    ]
    return {"arm": best["name"], "factor": factor, "before": before, "after": after}


def _limit_lines(summary: dict[str, Any], rows: list[dict[str, Any]]) -> list[str]:
    """Against each patient's physical limit (``hilctl oracle``): what can be reached, how
    much of it each arm reaches, and the goals of the replan at the limit."""
    if summary.get("fraction_90pct_reachable") is None:
        return []
    base = [r for r in rows if r["arm"] == "none"]
    unreachable = [r for r in base if not r["reduction_oracle_pct"] >= 90.0]
    wider = sum(r["reduction_oracle_1p5x_pct"] >= 90.0 for r in unreachable)
    deeper = sum(r["reduction_oracle_full_depth_pct"] >= 90.0 for r in unreachable)
    lines = [
        "",
        "### Against each patient's physical limit",
        "",
        "Each patient's oracle (`hilctl oracle patients/NNNN.toml --seed S`, docs/design.md) is "
        "the best final tip its true plant allows within ±F_max and no force past d_l2. It "
        f"reaches a 90 % reduction for {100 * summary['fraction_90pct_reachable']:.1f} % of the "
        f"patients (its p5: {summary['oracle_reduction_pct_p5']:.1f} %). Of the "
        f"{len(unreachable)} it cannot bring there, {wider} could with 1.5 × F_max and "
        f"{deeper} with force to the full depth: the force limit binds them, and their miss "
        "is not the loop's. The oracle's force reference TV p50: "
        f"{summary['oracle_force_reference_tv_n_p50']:.1f} N.",
        "",
        "| arm | efficiency p5 / p50 (%) | within 0.1 mm of the oracle | seed mean p95 (mm) "
        "| worst seed mean (mm) |",
        "|---|---|---|---|---|",
    ]
    for a in summary["arms"]:
        seeds = [r["seed_error_mean_mm"] for r in rows if r["arm"] == a["name"]]
        lines.append(
            f"| {a['name']} | {a['efficiency_pct_p5']:.1f} / {a['efficiency_pct_p50']:.1f} | "
            f"{100 * a['fraction_within_0p1mm_of_oracle']:.1f} % | "
            f"{a['seed_error_mean_mm_p95']:.2f} | {max(seeds):.2f} |"
        )
    lines += ["", "Goals of the replan at the limit (within 0.1 mm of the oracle for ≥ 95 %, "
              "every seed mean ≤ 1 mm, the seed mean's p95 ≤ 0.5 mm):", ""]  # fmt: skip
    for a in summary["arms"]:
        if a["strategy"] != "replan" or a["overrides"]:
            continue
        seeds = [r["seed_error_mean_mm"] for r in rows if r["arm"] == a["name"]]
        checks = [
            (a["fraction_within_0p1mm_of_oracle"] >= 0.95, "within 0.1 mm"),
            (max(seeds) <= 1.0, "every seed mean ≤ 1 mm"),
            (a["seed_error_mean_mm_p95"] <= 0.5, "p95 ≤ 0.5 mm"),
        ]
        said = ", ".join(f"{what} {'met' if ok else 'not met'}" for ok, what in checks)
        lines.append(f"- {a['name']}: {said}.")
    paper = [
        a for a in summary["arms"] if a["strategy"] == "paper" and a["controller"] == "rl-apid"
    ]
    if len(paper) > 1:
        lines += [
            "",
            "The paper's strategy with and without the paper's headroom (RL-APID):",
            "",
            "| arm | plan's bound | reduction p50 (%) | ≥ 90 % | efficiency p50 (%) | "
            "seed error p50 (mm) | path RMS p50 (mm) |",
            "|---|---|---|---|---|---|---|",
        ]
        for a in paper:
            frac = a["overrides"].get("plan.force_fraction", 1.0)
            lines.append(
                f"| {a['name']} | {frac:g} × F_max | {a['reduction_pct_p50']:.1f} | "
                f"{100 * a['fraction_reduction_ge_90']:.1f} % | {a['efficiency_pct_p50']:.1f} | "
                f"{a['seed_error_mean_mm_p50']:.2f} | {a['path_rms_mm_p50']:.2f} |"
            )
    return lines


def _pct(v: list[float], q: float) -> float:
    a = np.asarray([x for x in v if isinstance(x, float) and np.isfinite(x)])
    return float(np.percentile(a, q)) if a.size else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", type=Path, default=ROOT / "config" / "studies" / "robustness.toml")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--throughput-patients", type=int, default=10)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "studies")
    ap.add_argument("--skip-study", type=Path, help="use this finished study directory")
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "results.md")
    args = ap.parse_args()

    root = args.skip_study or _study(args.study, args.out, "--workers", str(args.workers))
    summary = json.loads((root / "summary.json").read_text(encoding="utf-8"))
    rows = _rows(root)

    # Throughput on a cut-down copy of the study (same arms and distributions); kept in the
    # study's directory, so that --skip-study reuses it.
    saved = root / "throughput.json"
    if saved.exists():
        throughput = json.loads(saved.read_text(encoding="utf-8"))
    else:
        throughput = _throughput(args.study, summary["patients"], args.throughput_patients)
        saved.write_text(json.dumps(throughput), encoding="utf-8")
    counterfactual = _more_force(root, rows, summary, factor=1.5)

    ratio = throughput["--workers 2"] / throughput["--workers 1"]
    base = summary["baseline"]
    lines = [
        "## Population: the robustness study",
        "",
        generated_by("python tools/population_results.py") + " `hilctl study run "
        f"{_shown(args.study)}` ({summary['patients']} patients, {summary['workers']} "
        f"workers, {summary['wall_s'] / 60:.1f} min), every patient's plant drawn over K and "
        "F_c ±50 %, layers, heterogeneity, stiffening, relaxation, an uncalibrated FBG "
        "needle and a drive off its tuning; the controller's model stays nominal.",
        "",
        "| arm | complete | reduction p5 / p50 | ≥ 90 % reduction | seed error p50 / p95 (mm) "
        "| seeds ≤ 1 mm | path RMS p50 / p95 (mm) | overshoot peak / at jumps p50 (%) "
        "| command TV p50 (mm) | reference TV p50 (N) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in [*summary["arms"], base]:

        def f(v: float | None, d: int = 2) -> str:
            return "—" if v is None else f"{v:.{d}f}"

        def pc(v: float | None) -> str:
            return "—" if v is None else f"{100 * v:.1f} %"

        lines.append(
            f"| {a['name']} | {a['runs_complete']} | {f(a['reduction_pct_p5'], 1)} / "
            f"{f(a['reduction_pct_p50'], 1)} % | {pc(a['fraction_reduction_ge_90'])} | "
            f"{f(a['seed_error_mean_mm_p50'])} / {f(a['seed_error_mean_mm_p95'])} | "
            f"{pc(a['fraction_seed_error_le_1'])} | {f(a['path_rms_mm_p50'])} / "
            f"{f(a['path_rms_mm_p95'])} | {f(a['force_overshoot_pct_p50'], 1)} / "
            f"{f(a.get('force_overshoot_jump_pct_p50'), 1)} | {f(a['command_tv_mm_p50'], 0)} | "
            f"{f(a.get('force_reference_tv_n_p50'), 1)} |"
        )
    lines += _limit_lines(summary, rows)
    best = max(summary["arms"], key=lambda a: a["fraction_reduction_ge_90"] or 0.0)
    goals = [
        ("≥ 95 % of patients reach ≥ 90 % reduction", best["fraction_reduction_ge_90"], 0.95),
        ("≥ 95 % have a mean seed error ≤ 1.0 mm", best["fraction_seed_error_le_1"], 0.95),
    ]
    lines += ["", f"Goals, best arm ({best['name']}):", ""]
    for text_, got, want in goals:
        value = got or 0.0
        verdict = "met" if value >= want else f"missed by {100 * (want - value):.1f} points"
        lines.append(f"- {text_}: {100 * value:.1f} % ({verdict}).")
    half, p50 = base["path_rms_mm_p50"] / 2, best["path_rms_mm_p50"]
    verdict = "met" if p50 <= half else f"missed by {p50 - half:.2f} mm"
    lines.append(
        f"- path RMS p50 ≤ half the uncorrected one ({half:.2f} mm): {p50:.2f} mm ({verdict})."
    )
    # What limits the patients that miss, measured on the best arm.
    arm = [r for r in rows if r["arm"] == best["name"] and r["state"] == "done"]
    miss = [r for r in arm if r["reduction_pct"] < 90.0]
    hit = [r for r in arm if r["reduction_pct"] >= 90.0]
    lines += [
        "",
        f"What limits the {len(miss)} patients of {best['name']} under 90 % (median, against "
        f"the {len(hit)} that reach it): *force at bound*, the share of the insertion before "
        "d_l2 with the force reference at the replan's bound; *estimate error*, the tip "
        "estimate's RMS error against the truth (what the loop can observe); *model error*, "
        "|true final tip − the last replan's prediction|; and the drawn values that differ most.",
        "",
        "| patients | force at bound (%) | estimate error (mm) | model error (mm) | "
        "uncorrected tip (mm) |",
        "|---|---|---|---|---|",
    ]
    for label, rs in (("under 90 %", miss), ("≥ 90 %", hit)):
        if not rs:
            continue
        model = [abs(r["final_tip_mm"] - r["final_tip_predicted_mm"]) for r in rs]
        lines.append(
            f"| {label} ({len(rs)}) | {_pct([r['force_at_bound_pct'] for r in rs], 50):.0f} | "
            f"{_pct([r['tip_estimate_rms_error_mm'] for r in rs], 50):.3f} | "
            f"{_pct(model, 50):.3f} | {_pct([abs(r['final_tip_none_mm']) for r in rs], 50):.2f} |"
        )
    keys = [k for k in rows[0] if k.startswith("plant.") and isinstance(rows[0][k], float)]
    if miss and hit:
        lines += ["", "| drawn value | median under 90 % | median ≥ 90 % |", "|---|---|---|"]
        for k in keys:
            a, b = _pct([r[k] for r in miss], 50), _pct([r[k] for r in hit], 50)
            lines.append(f"| `{k}` | {a:.3g} | {b:.3g} |")
    lines += [
        "",
        f"The force bound, measured: the {len(counterfactual['before'])} worst patients of "
        f"{counterfactual['arm']} again with F_max × {counterfactual['factor']:g}, same "
        "seeds: reduction median "
        f"{np.median(counterfactual['before']):.1f} % → {np.median(counterfactual['after']):.1f} %"
        f" (worst {min(counterfactual['before']):.1f} % → {min(counterfactual['after']):.1f} %).",
    ]
    pid = next((a for a in summary["arms"] if a["controller"] == "pid"), None)
    rl = next(
        (a for a in summary["arms"] if a["controller"] == "rl-apid" and a["strategy"] == "replan"),
        None,
    )
    if pid and rl:
        off = next((a for a in summary["arms"] if a["overrides"].get("rl_apid.alpha_w") == 0), None)
        met = (
            rl["force_overshoot_jump_pct_p50"] <= pid["force_overshoot_jump_pct_p50"]
            and rl["command_tv_mm_p50"] < pid["command_tv_mm_p50"]
        )
        lines += [
            "",
            "RL-APID against PID (replan, the population's medians): overshoot at the jumps "
            f"{rl['force_overshoot_jump_pct_p50']:.1f} % against "
            f"{pid['force_overshoot_jump_pct_p50']:.1f} % (raw peak "
            f"{rl['force_overshoot_pct_p50']:.1f} against {pid['force_overshoot_pct_p50']:.1f} "
            f"%), command TV {rl['command_tv_mm_p50']:.0f} mm against "
            f"{pid['command_tv_mm_p50']:.0f} mm: the paper's claim (less of both) is "
            + ("met." if met else "not met."),
        ]
        if off:
            lines[-1] += (
                f" With the learner off (α_w = 0, {off['name']}): "
                f"{off['force_overshoot_jump_pct_p50']:.1f} % at the jumps, TV "
                f"{off['command_tv_mm_p50']:.0f} mm. What the learner does to the overshoot "
                "is in docs/design.md (RL-APID as the paper derives it)."
            )
    lines += [
        "",
        f"Throughput ({args.throughput_patients} patients × "
        f"{len(summary['arms']) + 1 + int(summary.get('fraction_90pct_reachable') is not None)}"
        " runs, "
        "one after the other on this 2-core VM):",
        "",
        "| cluster | patient runs per minute |",
        "|---|---|",
        *[f"| {k} | {v:.1f} |" for k, v in throughput.items()],
        "",
        f"`--workers 2` against `--workers 1`: ×{ratio:.2f}.",
    ]

    text = "\n".join(lines)
    replace_section(args.doc, "population", text, title="# Closed-loop results")
    print(text)
    print(f"study: {root}", file=sys.stderr)
    return 0


def _shown(path: Path) -> str:
    p = path.resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def _scenario_of(study_text: str) -> str:
    import tomllib

    return str(tomllib.loads(study_text)["study"]["scenario"])


if __name__ == "__main__":
    sys.exit(main())
