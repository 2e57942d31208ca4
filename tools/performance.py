#!/usr/bin/env python3
"""Write docs/performance.md: every speed figure of spec §8, each with the command that
measures it and its target, measured now on this machine.

Each figure is one invocation of a ``hilctl`` command (its JSON read back), or for the
paper's session the wall time of ``hilctl session run`` on it. A shared machine's speed
moves from one hour to the next: a figure set beside a target is this sitting's; a change
of code is judged by a paired bench in one invocation (``hilctl bench lockstep --against
REV``), never by two figures from different sittings.

Usage: python tools/performance.py [--realtime-seconds 20] [--lockstep-runs 8]
       [--out docs/performance.md]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from hilctl.devtools.docs import generated_by

ROOT = Path(__file__).resolve().parents[1]
SESSION = "config/sessions/paper-2025.toml"


def hilctl(*args: str) -> dict[str, Any]:
    """``hilctl ARGS --json``, its one JSON object."""
    out = subprocess.run(
        [sys.executable, "-m", "hilctl", *args, "--json"],
        capture_output=True, text=True, cwd=ROOT, check=False,
    )  # fmt: skip
    if out.returncode != 0:
        raise SystemExit(f"performance: hilctl {' '.join(args)}: {out.stderr.strip()[-500:]}")
    result: dict[str, Any] = json.loads(out.stdout)
    return result


def session_wall_s() -> float:
    """The paper's session in lockstep, every run recorded, the report written (s)."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "hilctl", "session", "run", SESSION, "--out", tmp],
            cwd=ROOT, check=True, capture_output=True,
        )  # fmt: skip
        return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realtime-seconds", type=float, default=20.0)
    ap.add_argument("--lockstep-runs", type=int, default=8)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "performance.md")
    args = ap.parse_args()
    if args.realtime_seconds <= 0 or args.lockstep_runs < 2:
        ap.error("--realtime-seconds must be positive and --lockstep-runs at least 2")
    model = hilctl("bench", "model")
    controller = hilctl("bench", "controller")
    fbg = hilctl("bench", "fbg")
    lockstep = hilctl("bench", "lockstep", "--runs", str(args.lockstep_runs), "--recording")
    session = session_wall_s()
    rt = hilctl("bench", "realtime", "--seconds", f"{args.realtime_seconds:g}")
    lo, hi = lockstep["recording_cost_pct_paired_ci90"]
    null_max = rt["null_latency_us_max"]
    rows = [
        ("reverse solve (Φ built), p99", f"{model['reverse_solve_us_p99']:.0f} µs", "≤ 50 µs",
         "`hilctl bench model`"),
        ("RL-APID update, p99", f"{controller['rl_apid_update_us_p99']:.1f} µs", "—",
         "`hilctl bench controller`"),
        ("FBG decode (file → tips)", f"{fbg['decode_frames_per_s']:,.0f} frames/s", "—",
         "`hilctl bench fbg`"),
        ("lockstep insertion, 80 mm (16 000 cycles), median",
         f"{lockstep['wall_s_median']:.2f} s ({lockstep['us_per_cycle_median']:.0f} µs a "
         "cycle)", "—", f"`hilctl bench lockstep --runs {args.lockstep_runs}`"),
        ("recording a lockstep insertion to run.mcap, paired median [90 %]",
         f"{lockstep['recording_cost_pct_paired_median']:+.1f} % [{lo:+.1f}, {hi:+.1f}]",
         "≤ 5 %", f"`hilctl bench lockstep --runs {args.lockstep_runs} --recording`"),
        ("the paper's session (15 runs, recorded, report)", f"{session:.1f} s", "≤ 20 s",
         f"`time hilctl session run {SESSION}`"),
        ("real time: hilctl's latency over the null controller's, p99",
         f"{rt['overhead_us_p99']:.0f} µs", "≤ 150 µs",
         f"`hilctl bench realtime --seconds {args.realtime_seconds:g}`"),
        ("real time: missed cycles over the null's", f"{rt['missed_over_null_pct']:+.2f} % "
         "of the frames", "≤ +0.2 %", "the same"),
        ("real time: latency max, hilctl against the null's",
         f"{rt['latency_us_max'] / 1000:.2f} ms against {null_max / 1000:.2f} ms",
         "≤ the null's + 1 ms", "the same"),
        ("real time: the host's longest stall (null runs)", f"{rt['host_stall_ms_max']:.1f} ms",
         "—", "the same"),
    ]  # fmt: skip
    lines = [
        "# Performance",
        "",
        generated_by(
            f"python tools/performance.py --realtime-seconds {args.realtime_seconds:g} "
            f"--lockstep-runs {args.lockstep_runs}"
        ),
        "",
        "Every figure of spec §8, measured in one sitting. Run any line's command yourself; "
        "`--json` gives every figure the bench has, units in the key names.",
        "",
        "| figure | now | target | command |",
        "|---|---|---|---|",
        *(f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows),
        "",
        "## How to compare two versions",
        "",
        "This kind of machine (a shared VM) runs up to 2× faster or slower from one day to "
        "the next and ±25 % within an hour, so two figures from different sittings do not "
        "compare. `hilctl bench lockstep --against REV --runs N` runs the same insertions on "
        "another git revision of hilctl (its source taken with `git archive`, in a worker "
        "process of its own) and on this tree, in turn, and gives the ratio of each pair with "
        "its bootstrap 90 % interval (`ratio_median`, `ratio_ci90`). A difference inside "
        "that interval is not one.",
        "",
        "## What this machine cannot show",
        "",
        "- Real time: spec §8's absolute targets (p99 ≤ 500 µs, max ≤ 2 ms, no missed cycle "
        "in 60 s) are for the lab PC with PREEMPT_RT and SocketCAN. A shared VM stalls for "
        "milliseconds at a time whatever runs on it, so the bench sets hilctl against a null "
        "controller on the same firmware_sim and transport, in one invocation, and the "
        "targets here are the relative ones.",
        "- The recording's cost: its 90 % interval here is several points wide, as wide as "
        "what a process doing nothing useful on the other core costs a run on this VM; "
        "whether it is under 5 % needs a machine with cores of its own.",
        "",
    ]
    args.out.write_text("\n".join(lines), encoding="utf-8")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
