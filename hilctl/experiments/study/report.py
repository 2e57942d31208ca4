"""A study's report.md and its plots: per arm the CDFs of the reduction, the path RMS and
the seed error, and (with the oracle) of the efficiency against each patient's physical
limit; scatter plots of the reduction against each drawn parameter; the 10 worst patients
per arm, by the gap to their oracle where there is one, with the commands that re-run each
one alone (``hilctl simulate`` and ``hilctl oracle``)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from hilctl.experiments.study.patients import patient_seed
from hilctl.experiments.study.schema import BASELINE, Study

WORST = 10


def _finite(rows: list[dict[str, Any]], key: str) -> np.ndarray:
    v = np.array([r[key] for r in rows], dtype=float)
    return v[np.isfinite(v)]


def write_study_report(
    study: Study, root: Path, table: list[dict[str, Any]], summary: dict[str, Any]
) -> Path:
    from matplotlib.figure import Figure  # lazy: heavy, and only a report draws

    arms = [a.name for a in study.file.arms]
    figs = []
    fig = Figure(figsize=(13, 3.8))
    axes = fig.subplots(1, 3)
    for ax, key, label in zip(
        axes,
        ("reduction_pct", "path_rms_mm", "seed_error_mean_mm"),
        ("final-tip reduction vs none (%)", "path RMS (mm)", "mean seed error (mm)"),
        strict=True,
    ):
        for arm in ([BASELINE] if key != "reduction_pct" else []) + arms:
            v = np.sort(_finite([r for r in table if r["arm"] == arm], key))
            if v.size:
                ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", label=arm)
        ax.set(xlabel=label, ylabel="fraction of patients")
        ax.grid(alpha=0.3)
    axes[0].axvline(90.0, color="grey", ls="--", lw=0.8)
    axes[2].axvline(1.0, color="grey", ls="--", lw=0.8)
    axes[2].legend(fontsize=8)
    fig.suptitle(f"{study.file.study.name}: {study.file.study.patients} patients")
    fig.tight_layout()
    figs.append(_save(fig, root / "cdf.png"))

    with_oracle = bool(_finite(table, "final_tip_oracle_mm").size)
    if with_oracle:
        fig = Figure(figsize=(6.5, 3.8))
        ax = fig.subplots()
        for arm in arms:
            v = np.sort(_finite([r for r in table if r["arm"] == arm], "efficiency_pct"))
            if v.size:
                ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", label=arm)
        ax.set(xlabel="efficiency: reduction over the oracle's (%)", ylabel="fraction of patients")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        figs.append(_save(fig, root / "efficiency.png"))

    matter = parameters_that_matter(study, table, arms[0])
    if matter:
        outcomes = (
            ("reduction_pct", "reduction (%)"),
            ("path_rms_mm", "path RMS (mm)"),
            ("seed_error_mean_mm", "seed error (mm)"),
        )
        fig = Figure(figsize=(3.6 * len(matter), 2.8 * len(outcomes)))
        axes2 = fig.subplots(len(outcomes), len(matter), squeeze=False)
        for i, (outcome, label) in enumerate(outcomes):
            for j, (key, rho) in enumerate(matter):
                ax = axes2[i][j]
                for arm in arms:
                    rs = [r for r in table if r["arm"] == arm]
                    ax.scatter([r[key] for r in rs], [r[outcome] for r in rs], s=6, label=arm)
                if i == len(outcomes) - 1:
                    ax.set_xlabel(f"{key} (ρ = {rho:+.2f})", fontsize=8)
                if j == 0:
                    ax.set_ylabel(label)
                ax.grid(alpha=0.3)
        axes2[0][0].legend(fontsize=7)
        fig.suptitle(f"Against the drawn values that matter most for {arms[0]} (Spearman ρ)")
        fig.tight_layout()
        figs.append(_save(fig, root / "scatter.png"))

    lines = [
        f"# Study report: {study.file.study.name}",
        "",
        f"{study.file.study.patients} patients drawn from `{study.path.name}` (seed "
        f"{study.file.study.seed}) on the scenario `{study.file.study.scenario}`; every patient "
        f"also runs `{BASELINE}`, its own baseline. {summary['workers']} workers, "
        f"{summary['wall_s']:.0f} s"
        + (
            f", {summary['patient_runs_per_min']:.1f} patient runs per minute."
            if summary["patient_runs_per_min"]
            else "."
        ),
        "",
        "| arm | strategy | controller | complete | reduction p5 / p50 (%) | ≥ 90 % reduction | "
        "seed error p50 / p95 (mm) | seeds ≤ 1 mm | path RMS p50 / p95 (mm) | overshoot p50 (%) "
        "| overshoot at jumps p50 (%) | command TV p50 (mm) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in [*summary["arms"], summary["baseline"]]:
        lines.append(
            f"| {a['name']} | {a['strategy']} | {a['controller']} | {a['runs_complete']} | "
            f"{_f(a['reduction_pct_p5'], 1)} / {_f(a['reduction_pct_p50'], 1)} | "
            f"{_pc(a['fraction_reduction_ge_90'])} | {_f(a['seed_error_mean_mm_p50'])} / "
            f"{_f(a['seed_error_mean_mm_p95'])} | {_pc(a['fraction_seed_error_le_1'])} | "
            f"{_f(a['path_rms_mm_p50'])} / {_f(a['path_rms_mm_p95'])} | "
            f"{_f(a['force_overshoot_pct_p50'], 1)} | "
            f"{_f(a['force_overshoot_jump_pct_p50'], 1)} | {_f(a['command_tv_mm_p50'], 0)} |"
        )
    if with_oracle:
        lines += _oracle_lines(summary, table)
    lines += ["", "## Plots", "", *[f"![{f}]({f})" for f in figs], ""]
    for arm in arms:
        lines += _worst_lines(study, table, arm, with_oracle)
    lines += [
        "Per run: `results.csv` (one row per patient × arm, the drawn values included); "
        "`patients/NNNN.toml` is each patient's resolved scenario; figures in `summary.json`.",
        "",
    ]
    report = root / "report.md"
    report.write_text("\n".join(lines), encoding="utf-8")
    return report


def _oracle_lines(summary: dict[str, Any], table: list[dict[str, Any]]) -> list[str]:
    """The physical limit's table: per arm the efficiency and how many land at the limit."""
    base = [r for r in table if r["arm"] == BASELINE]
    unreachable = [r for r in base if not r["reduction_oracle_pct"] >= 90.0]
    lines = [
        "",
        "## Against each patient's physical limit (`hilctl oracle`)",
        "",
        f"The oracle (the best final tip on the patient's true plant within ±F_max and no "
        f"force past d_l2) reaches a 90 % reduction for "
        f"{_pc(summary['fraction_90pct_reachable'])} of the patients; "
        f"{len(unreachable)} cannot reach it at all, and a miss there is not the loop's.",
        "",
        "| arm | efficiency p5 / p50 (%) | within 0.1 mm of the oracle | "
        "force reference TV p50 (N) |",
        "|---|---|---|---|",
    ]
    for a in summary["arms"]:
        lines.append(
            f"| {a['name']} | {_f(a['efficiency_pct_p5'], 1)} / {_f(a['efficiency_pct_p50'], 1)}"
            f" | {_pc(a['fraction_within_0p1mm_of_oracle'])} | "
            f"{_f(a['force_reference_tv_n_p50'], 1)} |"
        )
    lines.append(
        f"| the oracle | 100 / 100 | 100 % | {_f(summary['oracle_force_reference_tv_n_p50'], 1)} |"
    )
    return lines


def _worst_lines(
    study: Study, table: list[dict[str, Any]], arm: str, with_oracle: bool
) -> list[str]:
    """The arm's worst patients: by the gap to their oracle (with one), else by reduction."""

    def badness(r: dict[str, Any]) -> float:
        v = -r["gap_to_oracle_mm"] if with_oracle else r["reduction_pct"]
        return v if math.isfinite(v) else -1e9

    rs = sorted((r for r in table if r["arm"] == arm), key=badness)[:WORST]
    overrides = next(a for a in study.file.arms if a.name == arm).described()
    lines = [
        f"## The {len(rs)} worst patients of {arm}",
        "",
        "| patient | reduction (%) | oracle's (%) | gap (mm) | final tip (mm) | seed error (mm) "
        "| state | re-run alone |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rs:
        seed = patient_seed(study.file.study.seed, r["patient"])
        patient = f"patients/{r['patient']:04d}.toml"
        cmd = (
            f"`hilctl simulate {patient} --strategy {r['strategy']} "
            f"--controller {r['controller']} --seed {seed}`"
        )
        if overrides:
            cmd += f" with {overrides} in the file"
        if with_oracle:
            cmd += f"; `hilctl oracle {patient} --seed {seed}`"
        lines.append(
            f"| {r['patient']} | {_f(r['reduction_pct'], 1)} | "
            f"{_f(r['reduction_oracle_pct'], 1)} | {_f(r['gap_to_oracle_mm'], 3)} | "
            f"{_f(r['final_tip_mm'], 3)} | {_f(r['seed_error_mean_mm'])} | {r['state']} | {cmd} |"
        )
    lines.append("")
    return lines


def parameters_that_matter(
    study: Study, table: list[dict[str, Any]], arm: str, most: int = 4
) -> list[tuple[str, float]]:
    """The numeric drawn values with the largest |Spearman ρ| against the reduction of
    ``arm`` (at most ``most``), with ρ."""
    rs = [r for r in table if r["arm"] == arm and math.isfinite(r["reduction_pct"])]
    out = []
    for key in study.keys:
        x = [r.get(key) for r in rs]
        if len(rs) < 3 or not all(isinstance(v, int | float) for v in x) or len(set(x)) < 2:
            continue
        rho = float(spearmanr(x, [r["reduction_pct"] for r in rs]).statistic)
        if math.isfinite(rho):
            out.append((key, rho))
    return sorted(out, key=lambda kv: -abs(kv[1]))[:most]


def _f(v: float | None, digits: int = 2) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _pc(v: float | None) -> str:
    return "—" if v is None else f"{100 * v:.0f} %"


def _save(fig: Any, path: Path) -> str:
    fig.savefig(path, dpi=110)
    return path.name
