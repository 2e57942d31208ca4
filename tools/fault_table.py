#!/usr/bin/env python3
"""The fault-injection figures (issues 7 and 12): every fault of the suite, N runs each,
against the daemon's real-time loop and firmware_sim as separate processes over
udp_multicast; and the controller SIGKILLed mid-insertion, timed on the bus at the end
effector. Writes its section of docs/faults.md (and prints it); tools/lab_faults.py writes the lab
PC's.

Usage: python tools/fault_table.py [--runs 3] [--out docs/faults.md]
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import tempfile
from pathlib import Path

from hilctl.devtools.docs import generated_by, replace_section
from hilctl.devtools.faultbench import (
    AT_DEPTH_MM,
    FAULTS_DOC_TITLE,
    FORCE_ZERO_N,
    KILL_DEPTH_MM,
    SUITE,
    run_controller_kill,
    run_fault,
    run_fault_retrying,
)

ROOT = Path(__file__).resolve().parents[1]


#: The faults a run must live through (not stopping is their expected outcome): a
#: temperature step, an FBG sequence that wraps, an FBG clock that goes back (counted).
RUN_THROUGH = ("temperature_step", "fbg_sequence_wrap", "fbg_clock_back")


def _run(kind: str) -> dict:  # type: ignore[type-arg]
    """One figure. A fault the run must live through runs once, with stall-tolerant
    silence timeouts."""
    if kind in RUN_THROUGH:
        r = run_fault(kind, tolerant=True)
        r["attempts"] = 1
        return r
    return run_fault_retrying(kind)


def _generic(reason: str) -> str:
    """A stop reason without its run-specific numbers (frame sequence, TCP port)."""
    reason = re.sub(r"FBG frame \d+", "FBG frame N", reason)
    return re.sub(r"127\.0\.0\.1:\d+", "127.0.0.1:PORT", reason)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "docs" / "faults.md"))
    args = ap.parse_args()
    if args.runs < 1:
        ap.error("--runs must be at least 1")
    rows, raw = [], {}
    for kind in SUITE:
        results = [_run(kind) for _ in range(args.runs)]
        for r in results:
            r.pop("result", None)
        raw[kind] = results
        times = [
            r["injection_to_zero_force_ms"]
            for r in results
            if r["injection_to_zero_force_ms"] is not None
        ]
        states = sorted({r["state"] for r in results})
        reasons = sorted({_generic(r["stop_reason"]) or "(none: run completed)" for r in results})
        complete = all(
            r["rows"] == r["good_cycles"]
            and (r["last_recorded_depth_mm"] or 0) >= AT_DEPTH_MM - 0.05
            for r in results
        )
        extra = ""
        if kind == "temperature_step":
            errs = [abs(r["tip_estimate_final_mm"] - r["true_tip_final_mm"]) for r in results]
            extra = f"final tip estimate error ≤ {max(errs):.3f} mm"
        elif kind in ("fbg_sequence_wrap", "fbg_clock_back"):
            faults = sorted({r["fbg_order_faults"] for r in results})
            extra = f"FBG order faults counted: {'/'.join(map(str, faults))}"
        rows.append(
            (
                kind,
                "/".join(states),
                "; ".join(reasons),
                f"{statistics.median(times):.1f}" if times else "—",
                f"{max(times):.1f}" if times else "—",
                results[0]["measured_at"] if times else "—",
                "yes" if complete else "NO",
                str(sum(r["attempts"] for r in results) - len(results)),
                extra,
            )
        )
    kills = []
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory() as tmp:
            k = run_controller_kill(tmp)
        k.pop("firmware_sim", None)
        kills.append(k)
    raw["controller_sigkill"] = kills
    lines = [
        "## On the bus: injection → zero-force command",
        "",
        generated_by(f"python tools/fault_table.py --runs {args.runs}") + " Each run: a 4 mm "
        "insertion at 2 mm/s in real time (1 kHz), the daemon's loop "
        "(`hilctl/control/realtime.py`) and "
        f"`python -m firmware_sim --clock realtime` as separate processes over udp_multicast "
        f"(ff11 group), FBG frames over firmware_sim's Hyperion stream, the fault from "
        f"{AT_DEPTH_MM} mm of depth (firmware_sim `[faults]`; `sigkill` is sent by the test). "
        "The time is from the injection to the first DriveCommand with Enable = 0 received by "
        "firmware_sim's drive, both stamped on CLOCK_MONOTONIC; for `sigkill` firmware_sim is "
        "dead, so it is the loop's own (kill → safe stop sent).",
        "",
        "The faults a run lives through (a temperature step, an FBG sequence that wraps "
        "from 2³²−1 to 0, an FBG timestamp that goes back) run once each and must end `done`; "
        "a wrap counts no fault, a clock that goes back counts one.",
        "",
        "| fault | end state | stop reason | median ms | max ms | measured at "
        "| data complete to the stop | re-runs (stall before injection) | note |",
        "|---|---|---|---|---|---|---|---|---|",
        *["| " + " | ".join(r) + " |" for r in rows],
        "",
        "`sigkill` here kills firmware_sim (the end effector). Re-runs: this VM loses 3–17 % "
        "of its CPU to the hypervisor (vmstat `st`) in stalls of ~20 ms; one longer than a "
        "silence timeout stops a run safely before the fault is reached, and the run is "
        "repeated (`hilctl/devtools/faultbench.py: run_fault_retrying`). The temperature step runs "
        "once, with stall-tolerant silence timeouts (100–200 ms), since it must not stop.",
        "",
        "## The controller killed: the end effector stops itself",
        "",
        f"`hilctl daemon` is SIGKILLed mid-insertion (a realtime session, 30 mm at 5 mm/s, "
        f"killed past {KILL_DEPTH_MM:g} mm with at least 0.5 N of corrective force applied), "
        "against `python -m firmware_sim --clock realtime`, separate processes. A third "
        "process listens on the bus and stamps the kill and every DriveStatus and StageStatus "
        "on CLOCK_MONOTONIC. *Stage stopped*: the first StageStatus at the depth the stage "
        f"then holds. *Force zero*: from the last DriveStatus with |force| > {FORCE_ZERO_N} N. "
        "firmware_sim reacts to the missing DriveCommands (command timeout, `[end_effector] "
        "watchdog_ms` = 20 ms: the stage stops and holds, the drive ramps to zero at 20 mm/s) "
        "and later to the missing heartbeat (`[end_effector] heartbeat_timeout_ms` = 300 ms); "
        "both faults stay latched until `hilctl fault-reset`. Measured by `tools/fault_table.py`; "
        "`tests/integration/test_faults.py::test_sigkill_of_the_controller_mid_insertion_the_end_effector_"
        "stops_itself` asserts ≤ 100 ms and ≤ 600 ms.",
        "",
        "| run | depth at kill (mm) | depth held (mm) | force at kill (N) | stage stopped (ms) "
        "| force zero (ms) | latched faults |",
        "|---|---|---|---|---|---|---|",
        *[
            f"| {i + 1} | {k['depth_at_kill_mm']:.3f} | {k['depth_held_mm']:.3f} | "
            f"{k['force_at_kill_n']:+.3f} | {k['stage_stopped_ms']:.1f} | "
            f"{k['force_zero_ms']:.1f} | {', '.join(k['latched_faults'])} |"
            for i, k in enumerate(kills)
        ],
        "",
    ]
    text = "\n".join(lines)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    replace_section(Path(args.out), "bus", text, title=FAULTS_DOC_TITLE)
    Path(args.out).with_suffix(".json").write_text(
        json.dumps(raw, indent=1, default=str), encoding="utf-8"
    )
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
