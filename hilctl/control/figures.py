"""The figures of one run from what it recorded: what every run has, lockstep or real time.

A real run has no ground truth: its tip is the FBG estimate, its force the load cell's, its
seeds the estimate at each seed depth. ``hilctl simulate`` adds the simulator's truth beside
these (``tip_deflection_final_mm``, ``seed_errors_mm``, ...); a report uses the truth where a
run carries it, else the estimate, and says which (:mod:`hilctl.experiments.report`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hilctl.control.loop import ControlLoop
from hilctl.core.metrics import jump_figures, run_metrics


def run_figures(loop: ControlLoop, wall_s: float) -> dict[str, Any]:
    """The run's figures without truth; units in the key names."""
    rec = loop.recorder
    t = rec.column("time_s")
    est, planned = rec.column("tip_estimate_mm"), rec.column("tip_planned_mm")
    f_ref, f_meas, cmd = (
        rec.column(c) for c in ("force_reference_n", "force_measured_n", "command_mm")
    )
    m = run_metrics(t, f_ref, f_meas, cmd) if t.size > 2 else None
    jumps = jump_figures(t, f_ref, f_meas)
    seeds = list(loop.seeds.estimate_errors_mm)
    return {
        "state": str(loop.state),
        "stop_reason": loop.stop_reason,
        "faults": list(loop.faults),
        "cycles": rec.n,
        "depth_final_mm": loop.status.depth_mm,
        "tip_estimate_final_mm": float(est[-1]) if est.size else math.nan,
        "tip_estimate_tracking_rms_mm": rms(est - planned),
        "tip_estimate_path_rms_mm": rms(est - loop.cfg.plan.desired_offset_mm),
        "seed_estimate_errors_mm": seeds,
        "seed_estimate_error_mean_mm": float(np.mean(seeds)) if seeds else math.nan,
        "force_overshoot_pct": peak_overshoot_pct(f_ref, f_meas),
        # At the reference's jumps, on the force low-passed at 20 Hz (hilctl.core.metrics):
        # the overshoot the paper speaks of, beside the raw peak's; settling and IAE.
        "force_reference_jumps": jumps.jumps,
        "force_overshoot_jump_pct": jumps.overshoot_pct,
        "force_overshoot_jump_raw_pct": jumps.overshoot_raw_pct,
        "force_settling_ms": jumps.settling_ms,
        "force_iae_n_s": jumps.iae_n_s,
        "force_tracking_rms_n": m.tracking_rms_n if m else math.nan,
        "command_total_variation": m.total_variation if m else math.nan,
        # Σ|ΔF_ref|: how much the force reference swings, which a real drive and real
        # tissue pay for (a reference that chatters to reach the tip is not free).
        "force_reference_tv_n": total_variation(f_ref),
        "can_rejected_frames": loop.codec.counters.rejected(),
        "fbg_bad_frames": loop.counters["fbg_bad"],
        # Frames out of order (repeated, back in sequence, a clock back or leaping ahead),
        # and frames missing between two: counted, none a reason to stop.
        "fbg_order_faults": loop.frame_order.faults,
        "fbg_frames_lost": loop.frame_order.lost,
        "replans": loop.counters["replans"],
        # Cycles whose F* a removal rule zeroed before d_l2 (over F_max, not finite).
        "force_removals": loop.counters["removed"],
        "stiffness_estimate_n_per_mm2": loop.tissue_estimate.stiffness_n_per_mm2,
        "cutting_force_estimate_n": loop.tissue_estimate.cutting_force_n,
        "wall_s": wall_s,
        # What the end effector said of itself (None: it did not, in this run).
        "end_effector": loop.status.identity.as_dict() if loop.status.identity else None,
    }


def total_variation(x: np.ndarray) -> float:
    """Σ|Δx| over the finite values; NaN where there are fewer than two."""
    x = x[np.isfinite(x)]
    return float(np.sum(np.abs(np.diff(x)))) if x.size > 1 else math.nan


def rms(x: np.ndarray) -> float:
    """RMS of the finite values; NaN where there are none (no truth in a real run)."""
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def peak_overshoot_pct(reference: np.ndarray, measured: np.ndarray) -> float:
    """How far the measured force's peak exceeds the reference's, in % of the reference's
    peak. (Per-step overshoot means little when the reverse model moves the reference every
    cycle.)"""
    if reference.size == 0 or not np.any(reference):
        return math.nan
    peak_ref = float(np.max(np.abs(reference)))
    return max(0.0, float(np.max(np.abs(measured))) - peak_ref) / peak_ref * 100.0
