"""``hilctl report DIR``: report.md, PNG plots and summary.json for a session (or one run).

Plots in the style of the paper: Fig 14 (tip trajectories per group), Fig 15 (the reverse
model's force against the applied force), Fig 16 (tip tracking error), Fig 17 (RL-APID's
adaptive gains); and a Table-2 style seed table: the error of each seed (distance between
the planned and the true seed position) per group, mean and standard error over the
repetitions. Incomplete runs are listed and left out of the statistics.

A lockstep run carries the simulator's truth (the true tip, the true seed positions); a real
run does not. Its tip is then the FBG estimate, its seed errors the estimate's distance from
plan at each seed depth, its force the load cell's, and the report says so: the summary's
``tip_source`` is ``"simulator truth"`` or ``"FBG estimate"``, and the truth keys are null.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.errors import HilctlError

INCOMPLETE = "INCOMPLETE"


def _runs(root: Path) -> list[dict[str, Any]]:
    runs = []
    dirs = (
        [root]
        if (root / "meta.json").exists()
        else sorted(p for p in root.iterdir() if (p / "meta.json").exists())
    )
    for d in dirs:
        meta = json.loads((d / "meta.json").read_text(encoding="utf-8"))
        meta["dir"] = d
        meta["complete"] = meta.get("complete", False) and not (d / INCOMPLETE).exists()
        cyc = d / "cycles.csv"
        meta["cycles"] = read_cycles(cyc) if cyc.exists() and cyc.stat().st_size > 0 else None
        runs.append(meta)
    if not runs:
        raise HilctlError(f"{root}: no runs (no meta.json) found")
    return runs


def read_cycles(path: Path) -> np.ndarray:
    """A run's cycles.csv as a structured array, a field per column (what
    ``np.genfromtxt(path, delimiter=",", names=True)`` gives, through numpy's compiled
    ``loadtxt``: ~10× faster, a third of a session's report).

    A last line cut short (the run's process killed while it wrote the file) is left out;
    a header without the Recorder's columns, or another line that is not the header's
    numbers, is a HilctlError naming the file."""
    lines = path.read_text(encoding="utf-8").splitlines()
    from hilctl.control.recorder import COLUMNS

    names = lines[0].strip().split(",") if lines else []
    missing = [c for c in COLUMNS if c not in names]
    if missing or len(set(names)) != len(names):
        raise HilctlError(
            f"{path}: not a cycles.csv: its header lacks {', '.join(missing) or 'nothing'}"
            f"{'' if len(set(names)) == len(names) else ' and names a column twice'}"
        )
    try:
        values = _numbers(lines[1:], len(names))
    except ValueError:
        try:
            values = _numbers(lines[1:-1], len(names))  # the last line cut short
        except ValueError as err:
            raise HilctlError(f"{path}: not a cycles.csv: {err}") from None
    out = np.empty(values.shape[0], dtype=[(name, np.float64) for name in names])
    for i, name in enumerate(names):
        out[name] = values[:, i] if values.size else []
    return out


def _numbers(lines: list[str], columns: int) -> np.ndarray:
    """The rows of ``lines``, ``columns`` numbers each (ValueError if not)."""
    if not lines:  # a run stopped before its first cycle: no rows
        return np.empty((0, columns))
    values = np.loadtxt(lines, delimiter=",", ndmin=2, dtype=np.float64)
    if values.shape[1] != columns:
        raise ValueError(f"{values.shape[1]} columns, the header names {columns}")
    return values


def _mean_se(values: list[float]) -> tuple[float, float]:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if a.size == 0:
        return math.nan, math.nan
    return float(a.mean()), float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else 0.0


TRUTH, ESTIMATE = "simulator truth", "FBG estimate"


def _has_truth(run: dict[str, Any]) -> bool:
    v = run["result"].get("tip_deflection_final_mm")
    return isinstance(v, int | float) and math.isfinite(v)


def _final_tip(run: dict[str, Any]) -> float:
    """The run's final tip: the truth where it has one, else the FBG estimate."""
    res = run["result"]
    key = "tip_deflection_final_mm" if _has_truth(run) else "tip_estimate_final_mm"
    v = res.get(key)
    return float(v) if isinstance(v, int | float) else math.nan


def _path_rms(run: dict[str, Any]) -> float:
    """The RMS of the tip's distance from the desired line over the insertion: the truth's
    where the run has one, else the FBG estimate's."""
    res = run["result"]
    key = "tip_path_rms_mm" if _has_truth(run) else "tip_estimate_path_rms_mm"
    v = res.get(key)
    return float(v) if isinstance(v, int | float) else math.nan


def _seed_errors(run: dict[str, Any]) -> list[float]:
    res = run["result"]
    key = "seed_errors_mm" if _has_truth(run) else "seed_estimate_errors_mm"
    return [float(x) for x in res.get(key) or [] if x is not None]


def _tip_column(cycles: Any) -> tuple[np.ndarray, str]:
    """The per-cycle tip to plot: true where recorded, else the estimate."""
    true = cycles["tip_true_mm"]
    if np.isfinite(true).any():
        return true, "true tip"
    return cycles["tip_estimate_mm"], "FBG tip estimate"


def write_report(root: str | Path) -> Path:
    """Write report.md, summary.json and the PNGs into ``root``; returns report.md."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root = Path(root)
    runs = _runs(root)
    groups = list(dict.fromkeys(r["group"] for r in runs))
    done = [r for r in runs if r["complete"]]
    seed_depths = _seed_depths(runs)
    base = {r["repetition"]: _final_tip(r) for r in done if r["controller"] == "none"}

    summary: dict[str, Any] = {
        "runs": len(runs),
        "complete_runs": len(done),
        "incomplete": [str(r["dir"].name) for r in runs if not r["complete"]],
        "groups": {},
    }
    for g in groups:
        rs = [r for r in done if r["group"] == g]
        truth = bool(rs) and all(_has_truth(r) for r in rs)
        tips = [_final_tip(r) for r in rs]
        errs = [_seed_errors(r) for r in rs]
        per_seed = [_mean_se([e[k] for e in errs if len(e) > k]) for k in range(len(seed_depths))]
        all_errs = [v for e in errs for v in e]
        red = [
            100 * (1 - abs(_final_tip(r)) / abs(base[r["repetition"]]))
            for r in rs
            if r["repetition"] in base and base[r["repetition"]]
        ]

        def mean_of(key: str, runs: list[dict[str, Any]] = rs) -> float:
            return _mean_se([r["result"].get(key, math.nan) for r in runs])[0]

        summary["groups"][g] = {
            "controller": rs[0]["controller"] if rs else None,
            "runs": len(rs),
            # What the tip and seed figures below are: the simulator's truth, or (a real
            # run) the FBG estimate. The truth-only keys are null for a real run.
            "tip_source": TRUTH if truth else ESTIMATE,
            "tip_final_mm_mean": _mean_se(tips)[0],
            "tip_final_mm_se": _mean_se(tips)[1],
            "tip_deflection_final_mm_mean": _mean_se(tips)[0] if truth else None,
            "tip_deflection_final_mm_se": _mean_se(tips)[1] if truth else None,
            "tip_estimate_final_mm_mean": mean_of("tip_estimate_final_mm"),
            "tip_path_rms_mm_mean": _mean_se([_path_rms(r) for r in rs])[0],
            "tip_path_rms_mm_se": _mean_se([_path_rms(r) for r in rs])[1],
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
    (root / "summary.json").write_text(json.dumps(_clean(summary), indent=1), encoding="utf-8")

    figs = []
    # Fig 14: tip trajectories per group.
    fig, axes = plt.subplots(
        1, len(groups), figsize=(4.2 * len(groups), 3.8), sharey=True, squeeze=False
    )
    for ax, g in zip(axes[0], groups, strict=True):
        tip_label = "true tip"
        for r in [r for r in runs if r["group"] == g and r["cycles"] is not None]:
            c = r["cycles"]
            tip, tip_label = _tip_column(c)
            ax.plot(c["depth_mm"], tip, lw=0.9, ls="-" if r["complete"] else ":")
        planned = next((r["cycles"] for r in runs if r["cycles"] is not None), None)
        if planned is not None:
            ax.plot(
                planned["depth_mm"],
                planned["tip_planned_mm"],
                "k--",
                lw=1.2,
                label="preoperative plan",
            )
            ax.legend(loc="upper left", fontsize=8)
        ax.axhline(0.0, color="grey", lw=0.6)
        ax.set(title=g, xlabel="insertion depth (mm)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"{tip_label} deflection (mm)")
    fig.suptitle("Tip trajectories per group (cf. paper Fig 14)")
    fig.tight_layout()
    figs.append(_save(fig, root / "fig14_tip_trajectories.png", plt))

    feedback = [
        r
        for r in runs
        if r["controller"] in ("rl-apid", "pid", "pid-positional") and r["cycles"] is not None
    ]
    pick = next((r for r in feedback if r["controller"] == "rl-apid"), None) or (
        feedback[0] if feedback else None
    )
    if pick is not None:
        c = pick["cycles"]
        fig, ax = plt.subplots(figsize=(9, 3.8))
        ax.plot(
            c["depth_mm"],
            c["force_reference_n"],
            "k",
            lw=1.0,
            label="reverse model F* (after the removal rules)",
        )
        ax.plot(c["depth_mm"], c["force_measured_n"], lw=0.7, label="applied (load cell)")
        ax.set(
            xlabel="insertion depth (mm)",
            ylabel="corrective force (N)",
            title=f"Predicted and applied force, {pick['group']} run "
            f"{pick['repetition']} (cf. paper Fig 15)",
        )
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        figs.append(_save(fig, root / "fig15_force.png", plt))

    fig, ax = plt.subplots(figsize=(9, 3.8))
    for g in groups:
        rs = [r for r in runs if r["group"] == g and r["cycles"] is not None and r["complete"]]
        if not rs:
            continue
        grid = np.linspace(0.0, max(float(r["cycles"]["depth_mm"].max()) for r in rs), 400)
        track = np.stack(
            [
                np.interp(
                    grid,
                    r["cycles"]["depth_mm"],
                    _tip_column(r["cycles"])[0] - r["cycles"]["tip_planned_mm"],
                )
                for r in rs
            ]
        )
        m = track.mean(axis=0)
        ax.plot(grid, m, label=g)
        if len(rs) > 1:
            se = track.std(axis=0, ddof=1) / math.sqrt(len(rs))
            ax.fill_between(grid, m - se, m + se, alpha=0.2)
    ax.axhline(0.0, color="grey", lw=0.6)
    ax.set(
        xlabel="insertion depth (mm)",
        ylabel="tip − plan (mm)",
        title="Tip tracking error, mean ± SE (cf. paper Fig 16)",
    )
    if ax.get_legend_handles_labels()[0]:  # no complete run: nothing to label
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    figs.append(_save(fig, root / "fig16_tracking_error.png", plt))

    rl = next((r for r in runs if r["controller"] == "rl-apid" and r["cycles"] is not None), None)
    if rl is not None:
        c = rl["cycles"]
        fig, axes2 = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
        for ax, key, label in zip(
            axes2, ("k_i", "k_p", "k_d"), ("K_I", "K_P", "K_D (mm/N)"), strict=True
        ):
            ax.plot(c["depth_mm"], c[key], lw=0.8)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes2[0].set_title(f"RL-APID gains, run {rl['repetition']} (cf. paper Fig 17)")
        axes2[-1].set_xlabel("insertion depth (mm)")
        fig.tight_layout()
        figs.append(_save(fig, root / "fig17_gains.png", plt))

    report = root / "report.md"
    report.write_text(_markdown(root, summary, groups, seed_depths, figs), encoding="utf-8")
    return report


def _seed_depths(runs: list[dict[str, Any]]) -> list[float]:
    for r in runs:
        cfg_path = r["dir"] / "config.json"
        if cfg_path.exists():
            return list(json.loads(cfg_path.read_text(encoding="utf-8"))["seeds"]["depths_mm"])
    return []


def _save(fig: Any, path: Path, plt: Any) -> str:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def _fmt(m: float | None, s: float | None = None, digits: int = 2) -> str:
    if m is None or not math.isfinite(m):
        return "—"
    return f"{m:.{digits}f}" + (f" ± {s:.{digits}f}" if s is not None and math.isfinite(s) else "")


def _markdown(
    root: Path,
    summary: dict[str, Any],
    groups: list[str],
    seed_depths: list[float],
    figs: list[str],
) -> str:
    lines = [
        f"# Session report: {root.name}",
        "",
        f"{summary['complete_runs']} of {summary['runs']} runs complete.",
    ]
    if summary["incomplete"]:
        lines.append(
            "Incomplete (left out of the statistics): " + ", ".join(summary["incomplete"]) + "."
        )
    lines += [
        "",
        "## Final tip deflection and seed placement",
        "",
        "| group | controller | runs | tip and seeds from | final tip (mm) | reduction vs none | "
        "path RMS (mm) | seed error (mm) | tip estimate RMS error (mm) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for g in groups:
        s = summary["groups"][g]
        red = s["reduction_vs_none_pct_mean"]
        lines.append(
            f"| {g} | {s['controller']} | {s['runs']} | {s['tip_source']} | "
            f"{_fmt(s['tip_final_mm_mean'], s['tip_final_mm_se'], 3)} | "
            f"{_fmt(red, None, 1) + ' %' if red is not None else '—'} | "
            f"{_fmt(s['tip_path_rms_mm_mean'], s['tip_path_rms_mm_se'])} | "
            f"{_fmt(s['seed_error_mm_mean'], s['seed_error_mm_se'])} | "
            f"{_fmt(s['tip_estimate_rms_error_mm_mean'], None, 3)} |"
        )
    lines += [
        "",
        "Values are mean ± standard error over the repetitions. The path RMS is the tip's "
        "distance from the desired line over the whole insertion: what the final tip hides. "
        "A real run has no ground "
        "truth: its tip and seed errors are the FBG estimate's (against the plan), and the "
        "estimate's own error cannot be measured (—).",
        "",
        "## Seed placement error by seed (cf. paper Table 2), mm, mean ± SE",
        "",
        "| group | " + " | ".join(f"seed at {d:g} mm" for d in seed_depths) + " |",
        "|---|" + "---|" * len(seed_depths),
    ]
    for g in groups:
        row = summary["groups"][g]["seed_error_mm_by_depth"]
        lines.append(f"| {g} | " + " | ".join(_fmt(x["mean"], x["se"]) for x in row) + " |")
    lines += ["", "## Plots", ""]
    lines += [f"![{f}]({f})" for f in figs]
    lines += [
        "",
        "Per-run data: `*/cycles.csv` (one row per cycle), `*/can.asc` (CAN trace), "
        "`*/config.json`, `*/meta.json`; figures in `summary.json`.",
        "",
    ]
    return "\n".join(lines)


def _clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
