"""``hilctl drive identify``'s result: the fit of a drive-identify run's cycles
(:mod:`hilctl.core.drive_fit`), turned into the ``[drive]`` keys hilctl's model has, the
controller gains they imply beside the current ones, and the ``[drive]`` override to paste.

The run itself is an ordinary supervised run of the control loop whose controller is the
excitation (:mod:`hilctl.core.drive_excitation`) and whose stage stays still; what it
recorded (the setpoint sent and the force seen, each cycle) is all the fit uses. The
contact stiffness is the fitted gain with the needle's compliance at c2 taken out, as the
model puts it in (:func:`hilctl.control.controllers.nominal_drive_model`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hilctl.config import HilctlConfig
from hilctl.control.controllers import (
    command_limits,
    needle_compliance_at_c2_mm_per_n,
    nominal_drive_model,
)
from hilctl.control.run import RunResult
from hilctl.core.drive_fit import MAX_GAIN_MISMATCH, MIN_R2, fit_drive, held_gains
from hilctl.core.pid import simc_gains

#: The figures' key of a drive-identify run's result.
KEY = "drive_identification"
#: The [drive] keys the identification sets, as the override gives them.
DRIVE_KEYS = ("time_constant_ms", "dead_time_ms", "contact_stiffness_n_per_mm")


def identified(result: RunResult, cfg: HilctlConfig) -> RunResult:
    """``result`` (a drive-identify run) with the identification in its figures
    (:data:`KEY`); a run that stopped, or whose excitation or fit failed, says why there
    (``ok`` false, ``failure``) and gives no values."""
    loop = result.loop
    figures = dict(result.figures)
    if loop is None or loop.excitation is None:
        figures[KEY] = {"ok": False, "failure": figures.get("stop_reason") or "no run"}
        return RunResult(figures, loop, result.interrupted)
    excitation = loop.excitation.summary()
    out: dict[str, Any] = {"ok": False, "failure": "", "excitation": excitation}
    out["force_n_max"] = excitation["force_n_max"]
    if figures.get("state") != "done":
        out["failure"] = f"the run stopped: {figures.get('stop_reason') or figures.get('state')}"
    elif excitation["failure"]:
        out["failure"] = str(excitation["failure"])
    else:
        out.update(_fit(loop.recorder, cfg, excitation))
    figures[KEY] = out
    return RunResult(figures, loop, result.interrupted)


def _fit(recorder: Any, cfg: HilctlConfig, excitation: dict[str, Any]) -> dict[str, Any]:
    dt = 1.0 / cfg.drive.tick_hz
    u, force = _on_the_tick_grid(recorder, cfg.drive.tick_hz)
    guess = (float(excitation["probe_gain_n_per_mm"]), cfg.drive.time_constant_ms,
             float(excitation["rest_offset_n"]))  # fmt: skip
    fit = fit_drive(u, force, dt, guess)
    compliance = needle_compliance_at_c2_mm_per_n(cfg)
    g = fit.gain_n_per_mm
    out: dict[str, Any] = {
        "gain_n_per_mm": g, "gain_n_per_mm_sd": fit.gain_sd,
        "r2": fit.r2, "residual_rms_n": fit.residual_rms_n, "samples": fit.samples,
    }  # fmt: skip
    if fit.r2 < MIN_R2:
        out["failure"] = (
            f"the drive's force is not the model's: the fit explains {100 * fit.r2:.0f} % of "
            f"it (at least {100 * MIN_R2:.0f} % needed); it saturates or is not linear"
        )
        return out
    settle = round(10 * fit.time_constant_ms / 1000.0 / dt)
    for held in held_gains(u, force, fit.offset_n, settle):
        if abs(held - g) > MAX_GAIN_MISMATCH * abs(g):
            out["failure"] = (
                f"the drive saturates: a held setpoint gave {held:.2f} N/mm, the fit "
                f"{g:.2f} N/mm (more than {100 * MAX_GAIN_MISMATCH:.0f} % apart)"
            )
            return out
    if g * compliance >= 1.0:
        out["failure"] = (
            f"the gain {g:.2f} N/mm is more than the needle alone allows "
            f"({1.0 / compliance:.2f} N/mm at c2): check [needle] and [geometry]"
        )
        return out
    kc = g / (1.0 - g * compliance)
    out.update(
        {
            "ok": True,
            "time_constant_ms": fit.time_constant_ms,
            "time_constant_ms_sd": fit.time_constant_sd,
            "dead_time_ms": (fit.delay_cycles - 1.0) * dt * 1000.0,
            "dead_time_ms_sd": fit.delay_sd * dt * 1000.0,
            "contact_stiffness_n_per_mm": kc,
            "contact_stiffness_n_per_mm_sd": fit.gain_sd / (1.0 - g * compliance) ** 2,
            "load_cell_offset_n": fit.offset_n,
            "load_cell_offset_n_sd": fit.offset_sd,
        }
    )
    out["drive_override"] = drive_override(out)
    out["gains"] = gains_side_by_side(cfg, out["drive_override"])
    return out


def _on_the_tick_grid(recorder: Any, tick_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The run's setpoints and forces one per tick: a tick without a cycle (a frame the
    loop missed) holds the last setpoint, as the drive does, and has no force."""
    ticks = np.round(recorder.column("time_s") * tick_hz).astype(np.int64)
    ticks -= ticks[0]
    u = np.zeros(int(ticks[-1]) + 1)
    force = np.full_like(u, np.nan)
    u[ticks] = recorder.column("command_mm")
    force[ticks] = recorder.column("force_measured_n")
    seen = np.zeros(u.size, dtype=bool)
    seen[ticks] = True
    last = np.maximum.accumulate(np.where(seen, np.arange(u.size), 0))
    return u[last], force


def drive_override(ident: dict[str, Any]) -> dict[str, float]:
    """The ``[drive]`` keys as the identification found them, rounded to what it resolves."""
    return {
        "time_constant_ms": round(float(ident["time_constant_ms"]), 2),
        "dead_time_ms": round(max(0.0, float(ident["dead_time_ms"])), 2),
        "contact_stiffness_n_per_mm": round(float(ident["contact_stiffness_n_per_mm"]), 3),
    }


def gains_side_by_side(cfg: HilctlConfig, override: dict[str, float]) -> dict[str, Any]:
    """The PID's SIMC gains and RL-APID's initial gains, for the config as it is and with
    the identified ``[drive]``."""
    new = cfg.model_copy(update={"drive": cfg.drive.model_copy(update=override)})
    return {"current": _gains(cfg), "identified": _gains(new)}


def _gains(cfg: HilctlConfig) -> dict[str, Any]:
    tau_c = cfg.controller.simc_tau_c_ms
    model = nominal_drive_model(cfg)
    g = simc_gains(model, command_limits(cfg).dt_s, None if tau_c is None else tau_c / 1e3)
    ceiling = cfg.rl_apid.gain_max_factor
    model_ms = {
        "gain_n_per_mm": model.gain_n_per_mm,
        "time_constant_ms": model.time_constant_s * 1e3,
        "loop_delay_ms": model.dead_time_s * 1e3,
    }
    pid = {"k_p": g.k_p, "k_i": g.k_i, "k_d": g.k_d}
    ceilings = {"k_i_max": ceiling * g.k_i, "k_p_max": ceiling * g.k_p}
    return {"model": model_ms, "pid": pid, "rl_apid_initial": {**pid, **ceilings}}


def override_toml(ident: dict[str, Any]) -> str:
    """The ``[drive]`` override as TOML to paste, with what it measured in comments."""
    o = ident["drive_override"]
    sd = {k: ident[f"{k}_sd"] for k in DRIVE_KEYS}
    lines = ["# hilctl drive identify: the drive as measured (± one standard deviation)", "[drive]"]
    for key in DRIVE_KEYS:
        lines.append(f"{key} = {o[key]:g}  # ± {sd[key]:.2g}")
    lines.append(
        f"# load_cell_offset_n: {ident['load_cell_offset_n']:+.3f} N "
        f"(± {ident['load_cell_offset_n_sd']:.1g}) read at zero setpoint: the load cell's "
        "offset and the needle's preload on the pusher; hilctl's model does not use it"
    )
    return "\n".join(lines) + "\n"
