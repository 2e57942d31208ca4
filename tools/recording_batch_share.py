#!/usr/bin/env python3
"""How much of a recorded lockstep insertion its batches take, for several batch sizes.

The run's side of a recording (:mod:`hilctl.recording`) marks each cycle and, every
``LOCKSTEP_BATCH_CYCLES`` cycles, copies the frames into the shared file. This tool times that
(``Recording.publish_cycles``, with ``perf_counter``) as a share of the run's own wall
time, which the host's speed moves much less than it moves the wall time itself. No
recorder process takes the file: what is timed is the run's side only. The batch sizes
alternate run by run in one process, so that all see the same minutes of this machine.

Usage: python tools/recording_batch_share.py [--runs 8] [--sizes 128,256,512,1024]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import hilctl.recording as recording
from hilctl.config import HilctlConfig
from hilctl.experiments.simulate import nominal_plan, simulate


class _NoRecorder:
    """A recorder process that takes every order and does nothing (the file is not read)."""

    alive = True
    error = ""

    def send(self, message: tuple[Any, ...]) -> bool:
        return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--sizes", default="128,256,512,1024")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    cfg = HilctlConfig()
    plan = nominal_plan(cfg)
    spent = [0.0]
    publish = recording.Recording.publish_cycles

    def timed(self: recording.Recording, n: int) -> None:
        t0 = time.perf_counter()
        publish(self, n)
        spent[0] += time.perf_counter() - t0

    recording.Recording.publish_cycles = timed  # type: ignore[method-assign]
    default = recording.LOCKSTEP_BATCH_CYCLES
    shares: dict[int, list[float]] = {b: [] for b in sizes}
    simulate(cfg, "rl-apid", seed=0, plan=plan)  # JIT caches, imports
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for run in range(args.runs):
                for b in sizes if run % 2 == 0 else sizes[::-1]:
                    recording.LOCKSTEP_BATCH_CYCLES = b
                    run_dir = Path(tmp) / f"{b}-{run}"
                    run_dir.mkdir()
                    rec = recording.Recording.start(
                        _NoRecorder(),  # type: ignore[arg-type]
                        run_dir, cfg, plan, {},
                    )  # fmt: skip
                    spent[0] = 0.0
                    out = simulate(
                        cfg, "rl-apid", seed=run, plan=plan, can_trace=rec,
                        keep={"attach": rec.attach},
                    )  # fmt: skip
                    rec.close()
                    rec.rings.unlink()
                    shares[b].append(100.0 * spent[0] / float(out["wall_s"]))
    finally:
        recording.Recording.publish_cycles = publish  # type: ignore[method-assign]
        recording.LOCKSTEP_BATCH_CYCLES = default
    print(f"{'cycles per batch':>16s} {'share of the run: median':>25s} {'min–max':>12s}")
    for b in sizes:
        s = shares[b]
        print(f"{b:16d} {statistics.median(s):23.2f} % {min(s):5.2f}–{max(s):.2f} %")


if __name__ == "__main__":
    main()
