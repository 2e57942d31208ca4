"""``hilctl bench oracle``: what the oracle costs against a lockstep insertion of the same
scenario, paired run by run (a shared machine's speed moves from one minute to the next):
each seed's oracle beside its ``replan`` RL-APID insertion, and the ratio of each pair.
The issue's budget is two insertions."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from hilctl.config import HilctlConfig
from hilctl.devtools.lockstep_bench import median_ci90
from hilctl.experiments.oracle import find_oracle
from hilctl.experiments.simulate import nominal_plan, simulate


def bench_oracle(cfg: HilctlConfig, runs: int = 3) -> dict[str, Any]:
    """``runs`` pairs (seeds 0 …) after one warm-up of each."""
    plan = nominal_plan(cfg)
    simulate(cfg, "rl-apid", seed=0, plan=plan)  # JIT caches, imports
    find_oracle(cfg, 0)
    oracle_s, lockstep_s, rounds = [], [], []
    for seed in range(runs):
        t0 = time.perf_counter()
        found = find_oracle(cfg, seed)
        oracle_s.append(time.perf_counter() - t0)
        rounds.append(found.best.rounds + sum(v.rounds for v in found.variants.values()))
        t0 = time.perf_counter()
        simulate(cfg, "rl-apid", seed=seed, plan=plan)
        lockstep_s.append(time.perf_counter() - t0)
    ratio = np.asarray(oracle_s) / np.asarray(lockstep_s)
    return {
        "pairs": runs,
        "oracle_s_median": float(np.median(oracle_s)),
        "lockstep_s_median": float(np.median(lockstep_s)),
        "oracle_over_lockstep_median": float(np.median(ratio)),
        "oracle_over_lockstep_ci90": median_ci90(ratio),
        "oracle_over_lockstep_max": float(np.max(ratio)),
        "plant_runs_median": float(np.median(rounds)) + 1.0,  # and the no-force run
    }
