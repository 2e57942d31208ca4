#!/usr/bin/env python3
"""What the run's ASC trace costs: python-can's ASCWriter against hilctl's batched one.

1. Per frame: the frames of one 80 mm lockstep insertion (as its trace saw them) written
   through ``can.ASCWriter`` and through :class:`hilctl.io.asc_trace.AscTrace`, in turn,
   ``--rounds`` times; µs per frame, and whether the two files are the same after their
   date line.
2. Per session run (``--runs N``): N pairs of whole recorded session runs
   (``session._one_run``: cycles.csv, can.asc, run.mcap) in this process, one with each
   writer, alternating which goes first; each run's CPU time (this process), and the
   median of the pairs' ratios.

Usage: python tools/asc_trace_cost.py [--rounds 3] [--runs 6]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import can

import hilctl.experiments.session as session
from hilctl.config import HilctlConfig
from hilctl.experiments.simulate import nominal_plan, simulate
from hilctl.io.asc_trace import AscTrace

ROOT = Path(__file__).resolve().parents[1]


class _Keep(can.Listener):
    def __init__(self) -> None:
        self.frames: list[can.Message] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append(
            can.Message(
                timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id, data=bytes(msg.data), is_rx=msg.is_rx,
            )
        )  # fmt: skip


def _write(cls: Any, path: Path, frames: list[can.Message]) -> float:
    t = time.perf_counter()
    writer = cls(str(path))
    for msg in frames:
        writer.on_message_received(msg)
    writer.stop()
    return time.perf_counter() - t


def per_frame(rounds: int, tmp: Path) -> None:
    cfg = HilctlConfig()
    keep = _Keep()
    simulate(cfg, "rl-apid", seed=1, plan=nominal_plan(cfg), can_trace=keep)
    frames = keep.frames
    times: dict[str, list[float]] = {"ASCWriter": [], "AscTrace": []}
    for _ in range(rounds):
        for name, cls in (("ASCWriter", can.ASCWriter), ("AscTrace", AscTrace)):
            times[name].append(_write(cls, tmp / f"{name}.asc", frames))
    same = (tmp / "ASCWriter.asc").read_text(encoding="utf-8").splitlines()[1:] == (
        tmp / "AscTrace.asc"
    ).read_text(encoding="utf-8").splitlines()[1:]
    for name, t in times.items():
        print(f"{name}: {statistics.median(t) / len(frames) * 1e6:.2f} µs a frame (median of "
              f"{rounds}, {len(frames)} frames)")  # fmt: skip
    print(f"same file after the date line: {same}")


def per_run(runs: int, tmp: Path) -> None:
    from hilctl.recording import close_recorder

    sess, cfg = session.load_session(ROOT / "config/sessions/paper-2025.toml")
    plan = nominal_plan(cfg)
    group = sess.groups[-1]
    cpu: dict[str, list[float]] = {"ASCWriter": [], "AscTrace": []}
    writers = {"ASCWriter": can.ASCWriter, "AscTrace": AscTrace}

    def one(name: str, seed: int) -> float:
        session.AscTrace = writers[name]  # type: ignore[misc]
        run_dir = tmp / f"{name}-{seed}-{time.monotonic_ns()}"
        run_dir.mkdir()
        c = time.process_time()
        session._one_run(cfg, group, seed, 0, plan, run_dir, "asc_trace_cost")
        return time.process_time() - c

    try:
        one("AscTrace", 0)  # warm: imports, JIT caches, the recorder process
        for k in range(runs):
            order = ("ASCWriter", "AscTrace") if k % 2 == 0 else ("AscTrace", "ASCWriter")
            for name in order:
                cpu[name].append(one(name, k + 1))
    finally:
        session.AscTrace = AscTrace  # type: ignore[misc]
        close_recorder()
    for name, t in cpu.items():
        print(f"{name}: CPU a run {', '.join(f'{x:.2f}' for x in t)} s")
    ratios = [b / a for a, b in zip(cpu["ASCWriter"], cpu["AscTrace"], strict=True)]
    print(f"median ratio AscTrace/ASCWriter: {statistics.median(ratios):.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--runs", type=int, default=0, help="pairs of whole session runs")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        per_frame(args.rounds, Path(tmp))
        if args.runs:
            per_run(args.runs, Path(tmp))


if __name__ == "__main__":
    main()
