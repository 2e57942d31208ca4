"""``hilctl study run``: a Monte-Carlo study over virtual patients, on Dask."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from hilctl.cli.common import EXIT_INTERRUPTED, print_json
from hilctl.errors import HilctlError, SessionInterrupted

#: Without a terminal, a line on stderr each time this share of the runs more has finished.
PROGRESS_LINE_EVERY = 0.05


def _progress_lines(name: str, arms: int) -> Callable[[int, int, float], None]:
    """A study's progress as lines on stderr (a log, a pipe), one per
    :data:`PROGRESS_LINE_EVERY` of the runs, as ``session run`` prints its own."""
    said = [-1.0]

    def progress(done: int, total: int, elapsed_s: float) -> None:
        share = done / total if total else 1.0
        if share - said[0] >= PROGRESS_LINE_EVERY or done == total:
            said[0] = share
            per_min = done / arms / elapsed_s * 60.0 if elapsed_s > 0 else 0.0
            print(
                f"[{done}/{total}] {name}: {done // arms} of {total // arms} patients, "
                f"{per_min:.1f} patients/min",
                file=sys.stderr,
                flush=True,
            )

    return progress


def cmd_study_run(args: argparse.Namespace) -> int:
    from hilctl.experiments.study import (  # lazy: loaded when the command runs
        load_study,
        run_study,
    )

    study = load_study(args.study)
    resume = Path(args.resume) if args.resume else None
    if resume is not None:
        try:
            started = json.loads((resume / "study.json").read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise HilctlError(f"{resume}: not a study directory ({err})") from None
        if started != json.loads(study.file.model_dump_json()):
            raise HilctlError(f"{resume}: was started from another study file than {args.study}")
    # The runs a patient takes: each arm, its baseline and (with it) its oracle.
    arms = len(study.file.arms) + 1 + int(study.file.study.oracle)

    def run(progress: object = None) -> Path:
        return run_study(
            study,
            out_root=Path(args.out) if args.out else None,
            resume=resume,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=progress,  # type: ignore[arg-type]
        )

    try:
        if sys.stderr.isatty() and not args.json:
            columns = (
                TextColumn("{task.description}"),
                BarColumn(),
                TextColumn("{task.completed:.0f}/{task.total:.0f} patients"),
                TextColumn("{task.fields[rate]}"),
                TimeRemainingColumn(),
            )
            with Progress(*columns, transient=True) as bar:
                # The total from the start: the columns format it (found by the pty test).
                total = study.file.study.patients
                task = bar.add_task(study.file.study.name, total=total, completed=0, rate="")

                def progress(done: int, total: int, elapsed_s: float) -> None:
                    per_min = done / arms / elapsed_s * 60.0 if elapsed_s > 0 else 0.0
                    bar.update(
                        task,
                        completed=done / arms,
                        total=total / arms,
                        rate=f"{per_min:.1f} patients/min",
                    )

                root = run(progress)
        else:
            root = run(_progress_lines(study.file.study.name, arms))
    except SessionInterrupted as err:
        print(f"hilctl: interrupted: {err}", file=sys.stderr)
        return EXIT_INTERRUPTED
    summary = json.loads((root / "summary.json").read_text(encoding="utf-8"))
    if args.json:
        print_json(summary)
        return 0
    print(f"study written to {root}; report: {root / 'report.md'}")
    for a in summary["arms"]:
        red, seeds = a["reduction_pct_p50"], a["fraction_seed_error_le_1"]
        print(
            f"  {a['name']}: reduction p50 {red:.1f} %, "
            f"{100 * (a['fraction_reduction_ge_90'] or 0):.0f} % of patients ≥ 90 %, "
            f"{100 * (seeds or 0):.0f} % with seeds ≤ 1 mm"
            if red is not None
            else f"  {a['name']}: no complete run"
        )
    return 0
