"""``hilctl simulate``, ``session run`` and ``report``: experiments in lockstep simulation."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from rich.progress import Progress

from hilctl.cli.common import load_scenario, print_json
from hilctl.errors import HilctlError


def cmd_simulate(args: argparse.Namespace) -> int:
    from hilctl.experiments.simulate import simulate  # lazy: loaded when the command runs

    cfg = load_scenario(args.config)
    if args.strategy:
        from hilctl.experiments.simulate import with_overrides  # lazy: loaded when the command runs

        cfg = with_overrides(cfg, loop={"strategy": args.strategy})
    out = simulate(cfg, args.controller, args.seed)
    if args.json:
        print_json(
            {
                k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                for k, v in out.items()
            }
        )
        return 0 if not out["faults"] else 1
    seeds = ", ".join(f"{e:.2f}" for e in out["seed_errors_mm"])
    print(
        f"{out['controller']}, seed {out['seed']}: {out['cycles']} cycles, final depth "
        f"{out['depth_final_mm']:.2f} mm, state {out['state']} ({out['wall_s']:.1f} s)"
    )
    print(
        f"true tip at the end {out['tip_deflection_final_mm']:+.3f} mm, path RMS "
        f"{out['tip_path_rms_mm']:.3f} mm; estimate RMS error "
        f"{out['tip_estimate_rms_error_mm']:.3f} mm; tracking RMS against the plan "
        f"{out['tip_tracking_rms_mm']:.3f} mm"
    )
    print(f"seed errors (mm): {seeds or 'none placed'}")
    print(
        f"force: overshoot {out['force_overshoot_pct']:.1f} %, tracking RMS "
        f"{out['force_tracking_rms_n']:.3f} N, command total variation "
        f"{out['command_total_variation']:.1f} mm"
    )
    if out["faults"]:
        print("faults: " + "; ".join(out["faults"]))
        return 1
    return 0


def cmd_session_run(args: argparse.Namespace) -> int:
    from hilctl.experiments.session import run_session  # lazy: loaded when the command runs

    if sys.stderr.isatty():
        with Progress(transient=True) as bar:
            task = bar.add_task("session", total=None)

            def progress(label: str, done: int, total: int) -> None:
                bar.update(task, description=label, completed=done, total=total)

            root = run_session(args.session, args.out, progress, args.jobs)
    else:

        def progress(label: str, done: int, total: int) -> None:
            print(f"[{done}/{total}] {label}", file=sys.stderr, flush=True)

        root = run_session(args.session, args.out, progress, args.jobs)
    print(f"session written to {root}; report: {root / 'report.md'}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from hilctl.experiments.report import write_report  # lazy: loaded when the command runs

    path = Path(args.dir)
    if not path.is_dir():
        raise HilctlError(f"{path}: not a directory")
    print(f"report: {write_report(path)}")
    return 0
