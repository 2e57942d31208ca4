"""A session's plots in the style of the paper: Fig 14 (tip trajectories per group), Fig 15
(the reverse model's force against the applied force), Fig 16 (tip tracking error), Fig 17
(RL-APID's adaptive gains). Each a PNG in the session's directory."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.experiments.report.runs import tip_column


def draw_figures(root: Path, runs: list[dict[str, Any]]) -> list[str]:
    """Every figure the runs allow, into ``root``; returns the files' names."""
    from matplotlib.figure import Figure  # lazy: heavy, and only a report draws

    groups = list(dict.fromkeys(r["group"] for r in runs))
    figs = []
    # Fig 14: tip trajectories per group.
    fig = Figure(figsize=(4.2 * len(groups), 3.8))
    axes = fig.subplots(1, len(groups), sharey=True, squeeze=False)
    for ax, g in zip(axes[0], groups, strict=True):
        tip_label = "true tip"
        for r in [r for r in runs if r["group"] == g and r["cycles"] is not None]:
            c = r["cycles"]
            tip, tip_label = tip_column(c)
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
    figs.append(_save(fig, root / "fig14_tip_trajectories.png"))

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
        fig = Figure(figsize=(9, 3.8))
        ax = fig.subplots()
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
        figs.append(_save(fig, root / "fig15_force.png"))

    fig = Figure(figsize=(9, 3.8))
    ax = fig.subplots()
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
                    tip_column(r["cycles"])[0] - r["cycles"]["tip_planned_mm"],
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
    figs.append(_save(fig, root / "fig16_tracking_error.png"))

    rl = next((r for r in runs if r["controller"] == "rl-apid" and r["cycles"] is not None), None)
    if rl is not None:
        c = rl["cycles"]
        fig = Figure(figsize=(9, 6))
        axes2 = fig.subplots(3, 1, sharex=True)
        for ax, key, label in zip(
            axes2, ("k_i", "k_p", "k_d"), ("K_I", "K_P", "K_D (mm/N)"), strict=True
        ):
            ax.plot(c["depth_mm"], c[key], lw=0.8)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes2[0].set_title(f"RL-APID gains, run {rl['repetition']} (cf. paper Fig 17)")
        axes2[-1].set_xlabel("insertion depth (mm)")
        fig.tight_layout()
        figs.append(_save(fig, root / "fig17_gains.png"))

    return figs


def _save(fig: Any, path: Path) -> str:
    fig.savefig(path, dpi=110)
    return path.name
