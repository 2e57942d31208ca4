"""A session's runs as its report reads them back from their directories: meta.json, the
cycles, and which figures a run has (the simulator's truth, or only the FBG estimate)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.control.recorder import COLUMNS
from hilctl.errors import HilctlError

#: The file a run that did not finish keeps, with the reason.
INCOMPLETE = "INCOMPLETE"
TRUTH, ESTIMATE = "simulator truth", "FBG estimate"


def read_runs(root: Path) -> list[dict[str, Any]]:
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
    ``loadtxt``, which is much faster).

    A last line cut short (the run's process killed while it wrote the file) is left out;
    a header without the Recorder's columns, or another line that is not the header's
    numbers, is a HilctlError naming the file."""
    lines = path.read_text(encoding="utf-8").splitlines()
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


def has_truth(run: dict[str, Any]) -> bool:
    v = run["result"].get("tip_deflection_final_mm")
    return isinstance(v, int | float) and math.isfinite(v)


def final_tip(run: dict[str, Any]) -> float:
    """The run's final tip: the truth where it has one, else the FBG estimate."""
    res = run["result"]
    key = "tip_deflection_final_mm" if has_truth(run) else "tip_estimate_final_mm"
    v = res.get(key)
    return float(v) if isinstance(v, int | float) else math.nan


def path_rms(run: dict[str, Any]) -> float:
    """The RMS of the tip's distance from the desired line over the insertion: the truth's
    where the run has one, else the FBG estimate's."""
    res = run["result"]
    key = "tip_path_rms_mm" if has_truth(run) else "tip_estimate_path_rms_mm"
    v = res.get(key)
    return float(v) if isinstance(v, int | float) else math.nan


def seed_errors(run: dict[str, Any]) -> list[float]:
    res = run["result"]
    key = "seed_errors_mm" if has_truth(run) else "seed_estimate_errors_mm"
    return [float(x) for x in res.get(key) or [] if x is not None]


def tip_column(cycles: Any) -> tuple[np.ndarray, str]:
    """The per-cycle tip to plot: true where recorded, else the estimate."""
    true = cycles["tip_true_mm"]
    if np.isfinite(true).any():
        return true, "true tip"
    return cycles["tip_estimate_mm"], "FBG tip estimate"


def seed_depths(runs: list[dict[str, Any]]) -> list[float]:
    for r in runs:
        cfg_path = r["dir"] / "config.json"
        if cfg_path.exists():
            return list(json.loads(cfg_path.read_text(encoding="utf-8"))["seeds"]["depths_mm"])
    return []
