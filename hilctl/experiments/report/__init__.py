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

A drive-identify session has a report of its own (:mod:`.identification`).
"""

from __future__ import annotations

from pathlib import Path

from hilctl.experiments.report.figures import draw_figures
from hilctl.experiments.report.identification import (
    is_identification,
    write_identification_report,
)
from hilctl.experiments.report.markdown import markdown
from hilctl.experiments.report.runs import INCOMPLETE, read_cycles, read_runs, seed_depths
from hilctl.experiments.report.summary import summarize
from hilctl.jsonout import write_json


def write_report(root: str | Path) -> Path:
    """Write report.md, summary.json and the PNGs into ``root``; returns report.md."""
    root = Path(root)
    runs = read_runs(root)
    if is_identification(runs):
        return write_identification_report(root, runs[0])
    depths = seed_depths(runs)
    summary = summarize(runs, depths)
    write_json(root / "summary.json", summary)
    figs = draw_figures(root, runs)
    groups = list(dict.fromkeys(r["group"] for r in runs))
    report = root / "report.md"
    report.write_text(markdown(root, summary, groups, depths, figs), encoding="utf-8")
    return report


__all__ = ["INCOMPLETE", "read_cycles", "write_report"]
