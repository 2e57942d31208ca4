"""In-process comparison of the force controllers on the drive plant (no CAN).

Each controller tracks the force reference of the nominal plan (its step on at d_l1 and off
at d_l2, at the insertion speed) with two intraoperative "reference jumps" in between, on the
nominal drive and on drives with ±50 % time constant and contact stiffness. The controllers
keep the gains tuned on the nominal drive throughout. Writes a Markdown table, a JSON file
and PNG plots in the style of the paper's Fig 15 (force tracking) and Fig 17 (gains).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.drive import DriveParams, LinearDrive
from hilctl.config import CONTROLLER_NAMES, HilctlConfig
from hilctl.control.controllers import make_controller, needle_compliance_at_c2_mm_per_n
from hilctl.core.metrics import mean_sd, run_metrics
from hilctl.core.rl_apid import RlApid

COMPARED = CONTROLLER_NAMES
VARIANTS: dict[str, dict[str, float]] = {
    "nominal": {},
    "tau x0.5": {"time_constant_ms": 0.5},
    "tau x1.5": {"time_constant_ms": 1.5},
    "k_c x0.5": {"contact_stiffness_n_per_mm": 0.5},
    "k_c x1.5": {"contact_stiffness_n_per_mm": 1.5},
}


def reference_profile(
    cfg: HilctlConfig, force_n: float, start_depth_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """(t in s, force reference in N) at the drive's tick rate over the whole insertion."""
    v = cfg.insertion.speed_mm_s
    dt = 1.0 / cfg.drive.tick_hz
    t = np.arange(0.0, cfg.insertion.depth_mm / v, dt)
    t_on, t_off = start_depth_mm / v, cfg.plan.force_stop_depth_mm / v
    ref = np.where((t >= t_on) & (t < t_off), force_n, 0.0)
    jump1, jump2 = t_on + 0.4 * (t_off - t_on), t_on + 0.7 * (t_off - t_on)
    ref = np.where((t >= jump1) & (t < jump2), 0.75 * force_n, ref)
    ref = np.where((t >= jump2) & (t < t_off), 0.9 * force_n, ref)
    return t, ref


def run_one(
    cfg: HilctlConfig,
    controller: str,
    drive: DriveParams,
    t: np.ndarray,
    ref: np.ndarray,
    seed: int,
) -> dict[str, np.ndarray]:
    ctl = make_controller(cfg, controller)
    plant = LinearDrive(drive, seed=seed)
    compliance = needle_compliance_at_c2_mm_per_n(cfg)
    y = plant.tick(0.0, needle_compliance_mm_per_n=compliance)
    meas = np.empty(t.size)
    cmd = np.empty(t.size)
    gains = np.full((t.size, 3), np.nan)
    for k in range(t.size):
        u = ctl.update(float(ref[k]), y)
        if isinstance(ctl, RlApid):
            gains[k] = ctl.gains
        y = plant.tick(u, needle_compliance_mm_per_n=compliance)
        meas[k] = y
        cmd[k] = u
    return {"measured_n": meas, "command_mm": cmd, "gains": gains}


def compare(
    cfg: HilctlConfig,
    seeds: int = 10,
    out_dir: Path | None = None,
    force_n: float = -4.0,
    start_depth_mm: float = 5.6,
) -> dict[str, Any]:
    """Run every controller on every drive variant for ``seeds`` noise seeds."""
    t, ref = reference_profile(cfg, force_n, start_depth_mm)
    base = DriveParams(**cfg.drive.model_dump())
    rows: list[dict[str, Any]] = []
    traces: dict[str, dict[str, np.ndarray]] = {}
    for variant, factors in VARIANTS.items():
        drive = dataclasses.replace(base, **{k: getattr(base, k) * f for k, f in factors.items()})
        for name in COMPARED:
            per: dict[str, list[float]] = {
                "overshoot_pct": [],
                "iae": [],
                "total_variation": [],
                "settling_time_s": [],
                "chattering_per_s": [],
                "tracking_rms_n": [],
            }
            for seed in range(seeds):
                run = run_one(cfg, name, drive, t, ref, seed)
                m = run_metrics(t, ref, run["measured_n"], run["command_mm"])
                for key in per:
                    per[key].append(getattr(m, key))
                if seed == 0 and variant == "nominal":
                    traces[name] = run
            row: dict[str, Any] = {"variant": variant, "controller": name}
            for key, values in per.items():
                row[key], row[key + "_sd"] = mean_sd(values)
            rows.append(row)
    result = {"seeds": seeds, "force_n": force_n, "start_depth_mm": start_depth_mm, "rows": rows}
    if out_dir is not None:
        _write(out_dir, result, t, ref, traces)
    return result


def table_markdown(result: dict[str, Any]) -> str:
    lines = [
        f"Force tracking over {result['seeds']} seeds (mean ± s.d.)",
        "",
        "| drive | controller | overshoot % | IAE (N·s) | total variation (mm) "
        "| settling (s) | chattering (1/s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['variant']} | {r['controller']} | {r['overshoot_pct']:.1f} ± "
            f"{r['overshoot_pct_sd']:.1f} | {r['iae']:.3f} ± {r['iae_sd']:.3f} | "
            f"{r['total_variation']:.1f} ± {r['total_variation_sd']:.1f} | "
            f"{r['settling_time_s']:.3f} | {r['chattering_per_s']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def _write(
    out: Path,
    result: dict[str, Any],
    t: np.ndarray,
    ref: np.ndarray,
    traces: dict[str, dict[str, np.ndarray]],
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    (out / "comparison.md").write_text(table_markdown(result), encoding="utf-8")
    (out / "comparison.json").write_text(json.dumps(result, indent=1), encoding="utf-8")

    fig, ax = plt.subplots(figsize=(9, 4.5))
    ax.plot(t, ref, "k--", lw=1.5, label="reference F*")
    for name in ("none", "pid", "rl-apid"):
        ax.plot(t, traces[name]["measured_n"], lw=0.8, label=f"measured, {name}")
    ax.set(
        xlabel="time (s)",
        ylabel="corrective force (N)",
        title="Force tracking on the nominal drive (cf. paper Fig 15)",
    )
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fig15_force_tracking.png", dpi=120)
    plt.close(fig)

    gains = traces["rl-apid"]["gains"]
    fig, axes = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
    for ax, k, label in zip(axes, range(3), ("K_I", "K_P", "K_D (mm/N)"), strict=True):
        ax.plot(t, gains[:, k], lw=0.8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_title("RL-APID gain adaptation on the nominal drive (cf. paper Fig 17)")
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(out / "fig17_gain_adaptation.png", dpi=120)
    plt.close(fig)
