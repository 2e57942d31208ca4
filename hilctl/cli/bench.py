"""``hilctl bench``: benchmarks that print figures."""

from __future__ import annotations

import argparse

from hilctl.cli.common import load_scenario, print_json, table
from hilctl.config import HilctlConfig
from hilctl.errors import HilctlError


def cmd_bench(args: argparse.Namespace) -> int:
    from hilctl.devtools import (  # lazy: loaded when the command runs
        bench,
        lockstep_bench,
        oracle_bench,
        realtime_bench,
        soak,
    )

    cfg = load_scenario(args.config) if args.config else HilctlConfig()
    if args.bench_command == "model":
        out = bench.bench_model(cfg, solves=args.solves)
    elif args.bench_command == "fbg":
        out = bench.bench_fbg(cfg, frames=args.frames)
    elif args.bench_command == "realtime":
        out = realtime_bench.bench_realtime(cfg, seconds=args.seconds, recording=args.recording)
    elif args.bench_command == "lockstep":
        out = lockstep_bench.bench_lockstep(
            cfg,
            runs=args.runs,
            controller=args.controller,
            recording=args.recording,
            against=args.against,
            config_path=args.config,
        )
    elif args.bench_command == "oracle":
        out = oracle_bench.bench_oracle(cfg, runs=args.runs)
    elif args.bench_command == "soak":
        if args.minutes <= 0:
            raise HilctlError("bench soak: --minutes must be above 0")
        out = soak.bench_soak(cfg, minutes=args.minutes)
    else:
        out = bench.bench_controller(cfg, cycles=args.cycles)
    if args.json:
        print_json(out)
        return 0
    table(f"bench {args.bench_command}", ["figure", "value"], list(out.items()))
    return 0
