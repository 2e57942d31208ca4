"""The report of a drive-identify session (``hilctl drive identify``): what was identified
against what the config says, how well the model fits, the ``[drive]`` override and the
gains it implies, and a plot of the excitation with the model's force over the measured."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.control.drive_identification import DRIVE_KEYS, KEY, override_toml
from hilctl.core.drive_fit import simulate
from hilctl.jsonout import write_json

PLOT = "drive_identification.png"


def is_identification(runs: list[dict[str, Any]]) -> bool:
    return len(runs) == 1 and KEY in runs[0].get("result", {})


def write_identification_report(root: Path, run: dict[str, Any]) -> Path:
    """report.md, summary.json (the identification) and the plot, into ``root``."""
    ident = run["result"][KEY]
    write_json(root / "summary.json", ident)
    config = json.loads((run["dir"] / "config.json").read_text(encoding="utf-8"))
    drive = config.get("drive", {})
    lines = [f"# Drive identification: {root.name}", ""]
    if not ident.get("ok"):
        lines += [f"**Not identified**: {ident.get('failure') or 'no result'}.", "",
                  "No `[drive]` override is given.", ""]  # fmt: skip
    else:
        lines += _tables(ident, drive)
    exc = ident.get("excitation") or {}
    if exc:
        lines += [
            "## Excitation",
            "",
            f"Force window ±{exc.get('force_window_n', float('nan')):g} N off the rest offset; "
            f"the largest force the excitation produced {ident.get('force_n_max', 0.0):.3f} N. "
            f"Probe step {exc.get('probe_mm', 0.0):.3f} mm, pseudo-random amplitude "
            f"±{exc.get('amplitude_mm', 0.0):.3f} mm, the stage still.",
            "",
        ]
    if _plot(root, run, ident):
        lines += [f"![{PLOT}]({PLOT})", ""]
    lines += ["Per-run data: `drive-identify/cycles.csv` (the setpoint and the force, each "
              "cycle), `can.asc`, `run.mcap`, `config.json`, `meta.json`.", ""]  # fmt: skip
    report = root / "report.md"
    report.write_text("\n".join(lines), encoding="utf-8")
    return report


def _tables(ident: dict[str, Any], drive: dict[str, Any]) -> list[str]:
    rows = ["| key | identified | config | change |", "|---|---|---|---|"]
    for key in (*DRIVE_KEYS, "load_cell_offset_n"):
        value, sd, now = ident[key], ident[f"{key}_sd"], drive.get(key)
        change = f"{100 * (value / now - 1):+.0f} %" if now and key in DRIVE_KEYS else "—"
        rows.append(f"| `{key}` | {value:.3f} ± {sd:.2g} | {now if now is not None else '—'} "
                    f"| {change} |")  # fmt: skip
    gains = ident["gains"]
    g_rows = ["| gains | current | identified |", "|---|---|---|"]
    for who, label in (("pid", "PID (SIMC)"), ("rl_apid_initial", "RL-APID initial")):
        for k in ("k_p", "k_i"):
            a, b = gains["current"][who][k], gains["identified"][who][k]
            g_rows.append(f"| {label} {k.upper()} | {a:.4g} | {b:.4g} |")
    return [
        "## Identified", "",
        *rows, "",
        f"Fit: {100 * ident['r2']:.2f} % of the force's variance explained, residual RMS "
        f"{ident['residual_rms_n']:.3f} N over {ident['samples']} cycles. The offset is the "
        "force at zero setpoint: the load cell's and the needle's preload on the pusher.", "",
        "## The `[drive]` override", "", "```toml", override_toml(ident).rstrip(), "```", "",
        "## Controller gains", "", *g_rows, "",
    ]  # fmt: skip


def _plot(root: Path, run: dict[str, Any], ident: dict[str, Any]) -> bool:
    cycles = run.get("cycles")
    if cycles is None or len(cycles) == 0:
        return False
    from matplotlib.figure import Figure  # lazy: heavy, and only a report draws

    t, u, force = cycles["time_s"], cycles["command_mm"], cycles["force_measured_n"]
    fig = Figure(figsize=(9.0, 5.0))
    ax_u, ax_f = fig.subplots(2, 1, sharex=True)
    ax_u.plot(t, u, lw=0.8)
    ax_u.set_ylabel("setpoint (mm)")
    ax_f.plot(t, force, lw=0.6, label="measured")
    if ident.get("ok"):
        dt = float(np.median(np.diff(t))) if len(t) > 1 else 1e-3
        delay = ident["dead_time_ms"] / 1000.0 / dt + 1.0
        model = simulate(np.asarray(u), dt, ident["gain_n_per_mm"], ident["time_constant_ms"],
                         delay, ident["load_cell_offset_n"])  # fmt: skip
        ax_f.plot(t, model, lw=0.8, label="model")
    ax_f.set_ylabel("force (N)")
    ax_f.set_xlabel("time (s)")
    ax_f.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(root / PLOT, dpi=110)
    return True
