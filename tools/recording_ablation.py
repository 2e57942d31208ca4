#!/usr/bin/env python3
"""Where a recorded lockstep insertion's extra time goes: the recording's parts switched off
one by one, the variants interleaved in one process, so that all see the same minutes of
this machine.

Variants (each an 80 mm insertion of the default config, seeds in turn):

- ``unrecorded``: no recording;
- ``attached``: a recording attached to the loop, its taps off, nothing stored;
- ``let_go``: the taps on, the frames let go at the end of each cycle, nothing stored;
- ``held``: the taps on, each cycle's mark taken, the frames held for a batch, not stored;
- ``stored``: the batches stored in the shared file, the recorder process stopped (SIGSTOP);
- ``recorded``: all of it, the recorder writing run.mcap beside the run.

Each recorded run waits for the recorder to have opened its file before it starts, and for
it to have finished it after (a stopped recorder drains the whole run then), so that no
variant's run has another's recording work beside it; each round starts with the next
variant in turn.

It prints, per variant, the lower quartile of the wall times (what the host's stalls move
least), the median, and the median of the ratios to the unrecorded run of the same round.
Its spread is about ±2 %: effects smaller than that are not resolved.

Usage: python tools/recording_ablation.py [--rounds 16] [--variants unrecorded,held,...]
"""

from __future__ import annotations

import argparse
import os
import signal
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.config import HilctlConfig
from hilctl.experiments.simulate import nominal_plan, simulate
from hilctl.recording import Recording, recorder
from hilctl.recording.rings import Rings

VARIANTS = ("unrecorded", "attached", "let_go", "held", "stored", "recorded")


def run(variant: str, cfg: HilctlConfig, plan: Any, seed: int, run_dir: Path) -> float:
    """One insertion of ``variant``; its wall time (s)."""
    if variant == "unrecorded":
        return float(simulate(cfg, "rl-apid", seed=seed, plan=plan)["wall_s"])
    run_dir.mkdir(parents=True)
    rec = Recording.start(recorder(), run_dir, cfg, plan, {"seed": str(seed)})
    _synced(rec)  # the file open before the run, in every variant (stopped ones included)
    add_cycles = Rings.add_cycles
    if variant in ("attached", "let_go", "held"):
        Rings.add_cycles = lambda self, *args: None  # type: ignore[method-assign]
    if variant == "attached":
        rec.publish_cycles = lambda n: None  # type: ignore[method-assign]
    if variant == "let_go":

        def let_go(n: int) -> None:
            rec.sent.clear()
            rec.received.clear()
            rec._frames.clear()

        rec.publish_cycles = let_go  # type: ignore[method-assign]

    def attach(loop: Any) -> None:
        rec.attach(loop)
        if variant == "attached":
            loop.fbg_tap = None

    stopped = variant in ("attached", "let_go", "held", "stored")
    if stopped:
        os.kill(rec.process.proc.pid, signal.SIGSTOP)
    try:
        trace = None if variant == "attached" else rec
        out = simulate(
            cfg, "rl-apid", seed=seed, plan=plan, can_trace=trace, keep={"attach": attach}
        )
    finally:
        if stopped:
            os.kill(rec.process.proc.pid, signal.SIGCONT)
        Rings.add_cycles = add_cycles  # type: ignore[method-assign]
    rec.close()
    # Its file finished before the next run starts: a stopped recorder drains the whole run
    # now, and that must not run beside the next variant's run (before 2026-12-18 it did,
    # and the recorder's cost was put on whichever variant came next).
    _synced(rec)
    return float(out["wall_s"])


def _synced(rec: Recording) -> None:
    if not rec.process.sync():
        raise SystemExit(f"recording_ablation: the recorder: {rec.process.error}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=16)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    args = ap.parse_args()
    variants = args.variants.split(",")
    if unknown := set(variants) - set(VARIANTS):
        ap.error(f"unknown variants {sorted(unknown)}; known: {', '.join(VARIANTS)}")
    if variants[0] != "unrecorded":
        variants.insert(0, "unrecorded")
    cfg = HilctlConfig()
    plan = nominal_plan(cfg)
    walls: dict[str, list[float]] = {v: [] for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        for v in variants:  # warm-up: JIT caches, imports, the recorder's start
            run(v, cfg, plan, 0, Path(tmp) / f"warm-{v}")
        for seed in range(args.rounds):
            k = seed % len(variants)  # each variant first in turn: none always follows another
            for v in variants[k:] + variants[:k]:
                walls[v].append(run(v, cfg, plan, seed, Path(tmp) / f"{v}-{seed}"))
        recorder().close()
    base = np.asarray(walls["unrecorded"])
    print(f"{'variant':12s} {'lower quartile':>15s} {'median':>8s} {'vs unrecorded':>14s}")
    for v in variants:
        w = np.asarray(walls[v])
        ratio = float(np.median(w / base))
        print(f"{v:12s} {np.percentile(w, 25):13.3f} s {np.median(w):6.3f} s {ratio - 1:+13.1%}")


if __name__ == "__main__":
    main()
