"""A session's report.md: the tables of the summary (:mod:`.summary`) and its plots."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any


def _fmt(m: float | None, s: float | None = None, digits: int = 2) -> str:
    if m is None or not math.isfinite(m):
        return "—"
    return f"{m:.{digits}f}" + (f" ± {s:.{digits}f}" if s is not None and math.isfinite(s) else "")


def markdown(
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
