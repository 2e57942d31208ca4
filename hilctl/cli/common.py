"""What every command shares: JSON and table output, the exit codes, the daemon's socket."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from firmware_sim.config import load_scenario as load_both
from hilctl.config import DaemonConfig, HilctlConfig, load_config

EXIT_USAGE = 2  # a user's mistake (a bad config, a missing file): one line on stderr
EXIT_INTERRUPTED = 130  # SIGINT or SIGTERM: stopped safely, what was recorded is kept


def print_json(obj: dict[str, Any]) -> None:
    """One strict JSON object on stdout: a figure that is not a number (NaN: a run that
    had no such figure) is null."""
    sys.stdout.write(json.dumps(_finite(obj), allow_nan=False) + "\n")


def _finite(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def table(title: str, columns: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
    table = Table(title=title)
    for c in columns:
        table.add_column(c, justify="right")
    for r in rows:
        table.add_row(*(f"{v + 0.0:.3f}" if isinstance(v, float) else str(v) for v in r))
    Console().print(table)


def every(depths: Sequence[float], spacing_mm: float = 10.0) -> list[int]:
    """Indices of the depths closest to multiples of ``spacing_mm`` (for readable tables)."""
    picks: list[int] = []
    target = spacing_mm
    for i, d in enumerate(depths):
        if d + 1e-9 >= target:
            picks.append(i)
            target += spacing_mm
    if depths and (not picks or picks[-1] != len(depths) - 1):
        picks.append(len(depths) - 1)
    return picks


def socket_path(args: argparse.Namespace) -> str:
    if args.socket:
        return str(args.socket)

    if args.config:
        return load_config(args.config).daemon.socket_path
    return DaemonConfig().socket_path


def load_scenario(path: str | Path) -> HilctlConfig:
    """A scenario file for a command: hilctl's sections and the simulator's, each validated
    by its own side, so that a typo anywhere in the file is one line whatever the command."""

    return load_both(path)[0]
