"""The config's rules that span keys, and every value that ends up in a CAN signal against
that signal's range in the DBC. Each problem names the key a user should change."""

from __future__ import annotations

import numpy as np

from hilctl.config.models import HilctlConfig
from hilctl.dbc import signal_limits


def cross_checks(cfg: HilctlConfig) -> list[tuple[str, str]]:
    """Rules that span keys; each problem names the key a user should change."""
    out: list[tuple[str, str]] = []
    n, g, ins = cfg.needle, cfg.geometry, cfg.insertion
    if n.inner_diameter_mm >= n.outer_diameter_mm:
        out.append(
            (
                "needle.inner_diameter_mm",
                f"{n.inner_diameter_mm} must be below outer_diameter_mm ({n.outer_diameter_mm})",
            )
        )
    if g.guide_to_force_mm >= g.guide_to_tissue_mm:
        out.append(
            (
                "geometry.guide_to_force_mm",
                f"{g.guide_to_force_mm} mm must be below guide_to_tissue_mm "
                f"({g.guide_to_tissue_mm} mm): the force acts between guide and tissue",
            )
        )
    if g.guide_to_tissue_mm + ins.depth_mm > n.length_mm:
        out.append(
            (
                "insertion.depth_mm",
                f"{ins.depth_mm} mm is beyond the needle: guide_to_tissue_mm + depth_mm = "
                f"{g.guide_to_tissue_mm + ins.depth_mm} mm > needle.length_mm = "
                f"{n.length_mm} mm",
            )
        )
    if cfg.model.step_mm > ins.depth_mm:
        out.append(("model.step_mm", f"{cfg.model.step_mm} mm is larger than insertion.depth_mm"))
    if cfg.plan.force_stop_depth_mm > ins.depth_mm:
        out.append(
            (
                "plan.force_stop_depth_mm",
                f"{cfg.plan.force_stop_depth_mm} mm is beyond insertion.depth_mm "
                f"({ins.depth_mm} mm)",
            )
        )
    fp = cfg.force_profile
    if fp.start_depth_mm > fp.stop_depth_mm:
        out.append(
            (
                "force_profile.start_depth_mm",
                f"{fp.start_depth_mm} mm is after stop_depth_mm ({fp.stop_depth_mm} mm)",
            )
        )
    for i, d in enumerate(cfg.seeds.depths_mm):
        if not 0.0 < d <= ins.depth_mm:
            out.append(
                (f"seeds.depths_mm[{i}]", f"{d} mm is outside the insertion (0, {ins.depth_mm}] mm")
            )
    f = cfg.fbg
    n_fib, n_gr = len(f.fibre_angles_deg), len(f.grating_positions_from_tip_mm)
    if n_fib < 3:
        msg = f"{n_fib} fibres: at least 3 are needed to separate bending from the common mode"
        out.append(("fbg.fibre_angles_deg", msg))
    if len(f.center_wavelengths_nm) != n_fib or any(
        len(row) != n_gr for row in f.center_wavelengths_nm
    ):
        msg = f"needs {n_fib} lists (one per fibre) of {n_gr} values (one per grating)"
        out.append(("fbg.center_wavelengths_nm", msg))
    elif f.calibration_per_mm is not None and np.asarray(f.calibration_per_mm).shape != (
        n_gr,
        2,
        n_fib,
    ):
        out.append(("fbg.calibration_per_mm", f"needs shape {n_gr} × 2 × {n_fib}"))
    window, f_max = cfg.drive_identification.force_window_n, cfg.plan.max_force_n
    if window >= f_max:
        msg = f"{window} N must be below plan.max_force_n ({f_max} N), the supervisor's limit"
        out.append(("drive_identification.force_window_n", msg))
    if cfg.demodulator.kind == "replay" and not cfg.demodulator.replay_path:
        out.append(("demodulator.replay_path", 'is needed when kind = "replay"'))
    if cfg.output.reserve_mb >= cfg.output.min_free_mb:
        out.append(("output.reserve_mb", "must be below output.min_free_mb"))
    if cfg.rl_apid.horizon_ms < cfg.drive.time_constant_ms:
        out.append(
            (
                "rl_apid.horizon_ms",
                f"{cfg.rl_apid.horizon_ms:g} ms must be at least the drive's lag "
                f"(drive.time_constant_ms = {cfg.drive.time_constant_ms:g} ms): a shorter "
                "horizon cannot see what a command does",
            )
        )
    if cfg.loop.replan_force_fraction_min > cfg.loop.replan_force_fraction:
        out.append(("loop.replan_force_fraction_min", "must not exceed replan_force_fraction"))
    if cfg.rl_apid.sigma_min > cfg.rl_apid.sigma_max:
        out.append(("rl_apid.sigma_min", "must not exceed sigma_max"))
    if any(b <= a for a, b in zip(cfg.seeds.depths_mm, cfg.seeds.depths_mm[1:], strict=False)):
        out.append(("seeds.depths_mm", "depths must increase"))
    out += dbc_checks(cfg)
    return out


def dbc_checks(cfg: HilctlConfig) -> list[tuple[str, str]]:
    """Every value that ends up in a CAN signal, against that signal's range in the DBC
    (read from the DBC, so that the two cannot drift apart). Out of range, the encoder
    would refuse the frame mid-run, or the end effector could not report the value that a
    safety stop watches for. A limit on a sum (the depth and force stops) names the key
    that alone is out of range, else the margin."""
    ins, loop, plan = cfg.insertion, cfg.loop, cfg.plan
    checks: tuple[tuple[tuple[tuple[str, float], ...], str, str, str], ...] = (
        # ((key, value), ...) summed; message; signal; what the signal carries
        ((("insertion.speed_mm_s", ins.speed_mm_s),), "StageCommand", "SpeedMmS", "stage speed"),
        ((("insertion.depth_mm", ins.depth_mm),), "StageCommand", "TargetDepthMm", "target depth"),
        (
            (("insertion.depth_mm", ins.depth_mm), ("loop.depth_margin_mm", loop.depth_margin_mm)),
            "StageStatus",
            "DepthMm",
            "reported depth; insertion.depth_mm + loop.depth_margin_mm is the depth stop",
        ),
        (
            (("controller.command_limit_mm", cfg.controller.command_limit_mm),),
            "DriveCommand",
            "SetpointMm",
            "pusher setpoint",
        ),
        (
            (("plan.max_force_n", plan.max_force_n), ("loop.force_margin_n", loop.force_margin_n)),
            "DriveStatus",
            "ForceN",
            "reported force; plan.max_force_n + loop.force_margin_n is the force stop",
        ),
    )
    out = []
    for terms, message, signal, what in checks:
        lo, hi = signal_limits(message, signal)
        value = sum(v for _, v in terms)
        if lo <= value <= hi:
            continue
        key = next((k for k, v in terms if not lo <= v <= hi), terms[-1][0])
        text = f"{value:g} is outside the DBC's {message}.{signal} range [{lo:g}, {hi:g}]"
        out.append((key, f"{text} ({what})"))
    return out
