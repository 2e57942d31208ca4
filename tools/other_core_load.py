#!/usr/bin/env python3
"""What work on the other core does to a lockstep insertion on this machine: the same
insertions with nothing beside them, with a process that does nothing useful beside them,
and recorded (the recorder process beside them), in one sitting.

A recorded run's recorder works on the second core while the run uses the first. If the
two vCPUs were independent, that work would cost the run nothing. This tool measures how
independent they are, with a null load that writes no file and touches no shared memory:

- ``none``: nothing else running;
- ``spin``: a ``SCHED_IDLE`` Python process spinning the whole run (100 % of the other core);
- ``duty``: a ``SCHED_IDLE`` Python process that spins ``--duty-ms`` of every 20 ms and
  sleeps the rest (the recorder's pattern: it wakes every 20 ms and drains; ~8 ms is its
  CPU a run spread over the run);
- ``duty_long``: the same share of the other core in bursts ten times as long (every
  200 ms);
- ``stream``: a ``SCHED_IDLE`` process streaming through a 32 MB numpy array, steadily
  (memory traffic, which the host's shared L3 and memory pass on);
- ``recorded``: the run recorded to a ``run.mcap`` as ``hilctl bench lockstep --recording``
  records it (its file finished before the next run starts).

Each round runs every variant once, each round starting with the next variant. It prints
each variant's median wall time, the median of its ratios to the ``none`` run of the same
round with a bootstrap 90 % interval, and, for ``recorded``, the recorder's CPU time a run
(from ``/proc``) as a share of the run's wall time.

Usage: python tools/other_core_load.py [--rounds 12] [--duty-ms 8]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hilctl.config import HilctlConfig
from hilctl.devtools.bench import _median_ci90, _recorded_run
from hilctl.experiments.simulate import nominal_plan, simulate
from hilctl.recording import recorder

VARIANTS = ("none", "spin", "duty", "duty_long", "stream", "recorded")

SPIN = "while True:\n    pass\n"
STREAM = "import numpy as np\na = np.ones(4_000_000)\nwhile True:\n    a *= 1.0000001\n"
DUTY = """
import sys, time
busy, period = float(sys.argv[1]) / 1000.0, float(sys.argv[2]) / 1000.0
while True:
    until = time.perf_counter() + busy
    while time.perf_counter() < until:
        pass
    time.sleep(max(0.0, period - busy))
"""


def _load(script: str, *args: str) -> subprocess.Popen[bytes]:
    """A null load on whichever core the run leaves (SCHED_IDLE, as the recorder is)."""
    proc = subprocess.Popen([sys.executable, "-c", script, *args])
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(proc.pid, os.SCHED_IDLE, os.sched_param(0))
    time.sleep(0.3)  # started, and on its core
    return proc


def _cpu_s(pid: int) -> float:
    """utime + stime of ``pid`` (s)."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--duty-ms", type=float, default=8.0)
    args = ap.parse_args()
    if not 0.0 < args.duty_ms < 20.0:
        ap.error("--duty-ms: between 0 and 20 (ms of every 20 ms)")
    if args.rounds < 1:
        ap.error("--rounds: at least 1")
    cfg = HilctlConfig()
    plan = nominal_plan(cfg)
    walls: dict[str, list[float]] = {v: [] for v in VARIANTS}
    recorder_share: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        simulate(cfg, "rl-apid", seed=0, plan=plan)  # JIT caches, imports
        _recorded_run(cfg, "rl-apid", 0, plan, Path(tmp) / "warm-up")  # the recorder started
        pid = recorder().proc.pid
        for r in range(args.rounds):
            k = r % len(VARIANTS)
            for v in VARIANTS[k:] + VARIANTS[:k]:
                seed = 1 + r
                if v == "recorded":
                    c0 = _cpu_s(pid)
                    wall = _recorded_run(cfg, "rl-apid", seed, plan, Path(tmp) / f"r{r}")[0]
                    recorder_share.append((_cpu_s(pid) - c0) / wall)
                else:
                    load = None
                    if v == "spin":
                        load = _load(SPIN)
                    elif v == "duty":
                        load = _load(DUTY, str(args.duty_ms), "20")
                    elif v == "stream":
                        load = _load(STREAM)
                    elif v == "duty_long":
                        load = _load(DUTY, str(10 * args.duty_ms), "200")
                    try:
                        wall = float(simulate(cfg, "rl-apid", seed=seed, plan=plan)["wall_s"])
                    finally:
                        if load is not None:
                            load.kill()
                            load.wait()
                walls[v].append(wall)
        recorder().close()
    base = np.asarray(walls["none"])
    print(
        f"{args.rounds} rounds; duty: {args.duty_ms:g} ms of every 20 ms, "
        f"duty_long: {10 * args.duty_ms:g} ms of every 200 ms"
    )
    print(f"{'variant':10s} {'median':>8s} {'vs none (paired)':>17s} {'90 % interval':>16s}")
    for v in VARIANTS:
        w = np.asarray(walls[v])
        paired = 100.0 * (w / base - 1.0)
        lo, hi = _median_ci90(paired)
        print(f"{v:10s} {np.median(w):6.3f} s {np.median(paired):+16.1f} % [{lo:+.1f}, {hi:+.1f}]")
    print(
        f"the recorder's CPU during a recorded run: {100 * np.median(recorder_share):.0f} % of "
        "the run's wall time (median; it includes finishing the file after the run)"
    )


if __name__ == "__main__":
    main()
