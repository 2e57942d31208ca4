#!/usr/bin/env python3
"""Lockstep insertions of another revision and of this tree, paired in one sitting.

This VM's speed moves by ±25 % within an hour, so two `hilctl bench lockstep` invocations
minutes apart do not compare. This tool keeps one warmed worker process per code base
(``REV`` checked out in a temporary git worktree, and this tree) and has them run one
insertion each, in turn, alternating which goes first; each pair is run at the same
moment, and the ratio of the two is what it prints, with the medians.

With ``--recorded`` each worker runs every seed twice, unrecorded and recorded to a
``run.mcap`` (``hilctl bench lockstep --recording``'s run), in turn; it prints each code
base's recording cost (the median of its seeds' recorded/unrecorded − 1) and the ratio of
the recorded runs.

Usage: python tools/lockstep_ab.py REV [--pairs 10] [--controller rl-apid] [--recorded]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: The worker: warm (JIT caches, imports, one insertion), then one insertion per seed read.
WORKER = """
import json, sys
from hilctl.config import HilctlConfig
from hilctl.experiments.simulate import nominal_plan, simulate
cfg = HilctlConfig(); plan = nominal_plan(cfg); controller = sys.argv[1]
simulate(cfg, controller, seed=0, plan=plan)
print("ready", flush=True)
for line in sys.stdin:
    out = simulate(cfg, controller, seed=int(line), plan=plan)
    print(json.dumps({"wall_s": out["wall_s"]}), flush=True)
"""

#: The worker with ``--recorded``: each seed unrecorded and recorded, in turn.
RECORDED_WORKER = """
import json, pathlib, shutil, sys
from hilctl.config import HilctlConfig
from hilctl.devtools.bench import _recorded_run
from hilctl.experiments.simulate import nominal_plan, simulate
cfg = HilctlConfig(); plan = nominal_plan(cfg); controller = sys.argv[1]
tmp = pathlib.Path(sys.argv[2])  # the driver's temporary directory: it goes with it

def recorded(seed, name):
    run_dir = tmp / name
    wall = _recorded_run(cfg, controller, seed, plan, run_dir)[0]  # its file finished
    shutil.rmtree(run_dir)  # ~12 MB a run
    return wall

simulate(cfg, controller, seed=0, plan=plan)
recorded(0, "warm")
print("ready", flush=True)
for k, line in enumerate(sys.stdin):
    seed, walls = int(line), {}
    for kind in ("plain", "recorded") if k % 2 == 0 else ("recorded", "plain"):
        if kind == "plain":
            walls[kind] = simulate(cfg, controller, seed=seed, plan=plan)["wall_s"]
        else:
            walls[kind] = recorded(seed, f"r{k}")
    print(json.dumps({"wall_s": walls["recorded"], "plain_s": walls["plain"]}), flush=True)
"""


def _worker(root: Path, controller: str, scratch: Path | None) -> subprocess.Popen[str]:
    """A warmed worker on ``root``'s code; ``scratch``: the recorded worker, its runs'
    files under that directory."""
    env = dict(os.environ, PYTHONPATH=str(root))
    script = [WORKER, controller]
    if scratch is not None:
        script = [RECORDED_WORKER, controller, str(scratch)]
    proc = subprocess.Popen(
        [sys.executable, "-c", *script],
        cwd=root, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    if proc.stdout.readline().strip() != "ready":
        raise SystemExit(f"lockstep_ab: the worker in {root} did not start")
    return proc


def _run(proc: subprocess.Popen[str], seed: int) -> dict[str, float]:
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.write(f"{seed}\n")
    proc.stdin.flush()
    out: dict[str, float] = json.loads(proc.stdout.readline())
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rev", help="the other revision (a commit, a tag, a branch)")
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--controller", default="rl-apid")
    ap.add_argument("--recorded", action="store_true", help="recorded runs, and their cost")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        other = Path(tmp) / "other"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(other), args.rev],
            check=True,
        )
        try:
            roots = {"other": other, "this": ROOT}
            procs = {}
            for name, root in roots.items():
                scratch = Path(tmp) / f"runs-{name}" if args.recorded else None
                if scratch is not None:
                    scratch.mkdir()
                procs[name] = _worker(root, args.controller, scratch)
            walls: dict[str, list[float]] = {"other": [], "this": []}
            cost: dict[str, list[float]] = {"other": [], "this": []}
            for i in range(args.pairs):
                seed = 1 + i % 5
                for name in ("this", "other") if i % 2 else ("other", "this"):
                    out = _run(procs[name], seed)
                    walls[name].append(out["wall_s"])
                    if "plain_s" in out:
                        cost[name].append(100.0 * (out["wall_s"] / out["plain_s"] - 1.0))
                print(
                    f"seed {seed}: {args.rev} {walls['other'][-1]:.3f} s, "
                    f"this tree {walls['this'][-1]:.3f} s, "
                    f"ratio {walls['this'][-1] / walls['other'][-1]:.3f}",
                    flush=True,
                )
            for proc in procs.values():
                proc.kill()
            ratios = [b / a for a, b in zip(walls["other"], walls["this"], strict=True)]
            print(
                f"median {args.rev} {statistics.median(walls['other']):.3f} s, this tree "
                f"{statistics.median(walls['this']):.3f} s, median ratio "
                f"{statistics.median(ratios):.3f}"
            )
            if args.recorded:
                print(
                    f"recording cost (median of the seeds' pairs): {args.rev} "
                    f"{statistics.median(cost['other']):.1f} %, this tree "
                    f"{statistics.median(cost['this']):.1f} %"
                )
        finally:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(other)], check=False
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
