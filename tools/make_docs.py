#!/usr/bin/env python3
"""Regenerate every figure file in docs/ and config/, each by the tool that owns it, in turn:
the closed-loop results, the paper's strategy, the population study and the replan's
candidates against its oracles, the drive's identification, RL-APID's variants
(docs/results.md, docs/paper-strategy.md), the faults on the bus and on the
lab PC with the soak (docs/faults.md, faults.json, faults-lab.json), the control socket under abuse
(docs/control-socket.md), the speed figures (docs/performance.md) and the Foxglove layout
(config/foxglove/hilctl-layout.json).

The whole set takes a few hours on 2 cores, most of it the 200-patient study; ``--only``
picks some. Each tool's own options are its defaults; run a tool by hand for others.

Usage: python tools/make_docs.py [--only NAME,...]   (names: the keys of TOOLS below)
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: name → the tool and its arguments, in the order they run (the population section goes
#: after the closed-loop results in the same file).
TOOLS = {
    "results": ["tools/closed_loop_results.py"],
    "paper": ["tools/paper_strategy.py"],
    "population": ["tools/population_results.py"],
    "candidates": ["tools/replan_candidates.py"],
    "drive": ["tools/drive_identification.py"],
    "rl-apid": ["tools/rl_apid_variants.py"],
    "faults": ["tools/fault_table.py"],
    "lab": ["tools/lab_faults.py"],
    "socket": ["tools/control_socket_load.py"],
    "performance": ["tools/performance.py"],
    "layout": ["tools/foxglove_layout.py"],
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--only", default=",".join(TOOLS), help="comma-separated, of: " + ", ".join(TOOLS)
    )
    args = ap.parse_args()
    chosen = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in chosen if n not in TOOLS]
    if unknown:
        ap.error(f"unknown: {', '.join(unknown)} (known: {', '.join(TOOLS)})")
    for name in chosen:
        t0 = time.monotonic()
        print(f"make_docs: {name}: {' '.join(TOOLS[name])}", file=sys.stderr, flush=True)
        done = subprocess.run([sys.executable, *TOOLS[name]], cwd=ROOT, stdout=subprocess.DEVNULL)
        if done.returncode != 0:
            print(f"make_docs: {name} failed (exit {done.returncode})", file=sys.stderr)
            return 1
        print(f"make_docs: {name}: {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
