"""``hilctl bench lockstep``: the wall time of whole lockstep insertions (``hilctl simulate``'s
path: both nodes, every frame through the codec, E2E and counters).

Paired, because a shared machine's speed moves from one minute to the next: with
``--recording`` each seed also runs recorded to a ``run.mcap``, the two alternating, and the
cost is the median of each seed's pair; with ``--against REV`` the same insertions run on
another revision of hilctl (a worker process on that revision's source, :mod:`.ab`) in turn
with this one, and what counts is the ratio of each pair. Each interval is a bootstrap 90 %
interval of the median (``scipy.stats.bootstrap``).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import bootstrap

from hilctl.config import HilctlConfig
from hilctl.core.planner import Plan
from hilctl.devtools import ab
from hilctl.errors import HilctlError
from hilctl.experiments.simulate import nominal_plan, run_lockstep, simulate
from hilctl.recording import RecorderProcess, Recording


def median_ci90(values: list[float] | np.ndarray) -> list[float]:
    """A bootstrap 90 % interval of the median of ``values`` (percentile method, a fixed
    seed: the same figures give the same interval); both ends the value itself when there
    is only one."""
    v = np.asarray(values, dtype=float)
    if v.size < 2 or np.all(v == v[0]):
        return [float(np.median(v)), float(np.median(v))] if v.size else [np.nan, np.nan]
    res = bootstrap(
        (v,), np.median, confidence_level=0.9, n_resamples=2000, method="percentile",
        random_state=np.random.default_rng(0),
    )  # fmt: skip
    ci = res.confidence_interval
    return [float(ci.low), float(ci.high)]


def bench_lockstep(
    cfg: HilctlConfig,
    runs: int = 5,
    controller: str = "rl-apid",
    recording: bool = False,
    against: str | None = None,
    config_path: str | None = None,
) -> dict[str, Any]:
    """Whole lockstep insertions after one warm-up run; the plan is made once, outside the
    timing, as a session does. ``recording``: the recording's cost, paired; ``against``:
    the ratio to another revision, paired (``config_path``: the scenario both load)."""
    if against is not None:
        return bench_against(against, runs, controller, config_path)
    plan = nominal_plan(cfg)
    simulate(cfg, controller, seed=0, plan=plan)  # JIT caches, imports
    walls, cpus, recorded, recorded_cpus, finish, cycles = [], [], [], [], [], 0
    with tempfile.TemporaryDirectory() as tmp, RecorderProcess() as recorder:
        if recording:
            _recorded_run(cfg, controller, 0, plan, Path(tmp) / "warm-up", recorder)
        for seed in range(runs):
            for recorded_now in (False, True) if seed % 2 == 0 else (True, False):
                if recorded_now and not recording:
                    continue
                c0 = time.process_time()
                if recorded_now:
                    run_dir = Path(tmp) / f"r{seed}"
                    wall, lag = _recorded_run(cfg, controller, seed, plan, run_dir, recorder)
                    recorded.append(wall)
                    finish.append(lag)
                    recorded_cpus.append(time.process_time() - c0)
                    continue
                out = simulate(cfg, controller, seed=seed, plan=plan)
                cpus.append(time.process_time() - c0)
                walls.append(float(out["wall_s"]))
                cycles = int(out["cycles"])
    w = np.asarray(walls)
    result: dict[str, Any] = {
        "controller": controller,
        "runs": runs,
        "depth_mm": cfg.insertion.depth_mm,
        "cycles_per_run": cycles,
        "wall_s_median": float(np.median(w)),
        "wall_s_min": float(w.min()),
        "wall_s_max": float(w.max()),
        "cpu_s_median": float(np.median(cpus)),
        "us_per_cycle_median": float(np.median(w)) / max(cycles, 1) * 1e6,
        "wall_s_runs": walls,
    }
    if recording:
        r = float(np.median(recorded))
        paired = [100.0 * (b / a - 1.0) for a, b in zip(walls, recorded, strict=True)]
        c = float(np.median(recorded_cpus))
        result |= {
            "recorded_wall_s_median": r,
            "recorded_wall_s_runs": recorded,
            "recording_cost_pct": 100.0 * (r - result["wall_s_median"]) / result["wall_s_median"],
            "recording_cost_pct_paired_median": float(np.median(paired)),
            "recording_cost_pct_paired_runs": paired,
            "recording_cost_pct_paired_ci90": median_ci90(paired),
            "recording_finish_s_median": float(np.median(finish)),
            "recorded_cpu_s_median": c,
            # The run process's own CPU, which a host's stall moves less than the wall
            # time; the recorder process's CPU is not in it.
            "recording_cost_cpu_pct": 100.0 * (c - result["cpu_s_median"]) / result["cpu_s_median"],
        }
    return result


def _recorded_run(
    cfg: HilctlConfig,
    controller: str,
    seed: int,
    plan: Plan,
    run_dir: Path,
    recorder: RecorderProcess,
) -> tuple[float, float]:
    """One insertion recorded as a session records it (without its ASC trace, which is not
    what is measured); its wall time, and how long after the run its file was finished
    (waited for here, so that the recorder's work does not fall into the next run)."""
    run_dir.mkdir(parents=True)
    rec = Recording.start(recorder, run_dir, cfg, plan, {"seed": str(seed)}, lockstep=True)
    out = run_lockstep(cfg, controller, seed=seed, plan=plan, observer=rec).figures
    t_end = time.perf_counter()
    rec.close()
    if not recorder.sync():
        raise HilctlError(f"bench: the recording of seed {seed}: {recorder.error}")
    return float(out["wall_s"]), time.perf_counter() - t_end


def bench_against(rev: str, pairs: int, controller: str, config_path: str | None) -> dict[str, Any]:
    """``pairs`` insertions on ``rev`` and on this tree, in turn (which goes first
    alternates), each pair at the same moment; the ratio this / ``rev`` per pair."""
    with (
        ab.Worker.on_revision(rev, controller, config_path) as other,
        ab.Worker.on_this_tree(controller, config_path) as this,
    ):
        walls: dict[str, list[float]] = {"against": [], "this": []}
        for i in range(pairs):
            seed = 1 + i % 5
            order = (("this", this), ("against", other)) if i % 2 else (
                ("against", other), ("this", this)
            )  # fmt: skip
            for name, worker in order:
                walls[name].append(worker.run(seed))
        ratios = [b / a for a, b in zip(walls["against"], walls["this"], strict=True)]
        return {
            "controller": controller,
            "against": rev,
            "against_revision": other.revision,
            "pairs": pairs,
            "wall_s_median_against": float(np.median(walls["against"])),
            "wall_s_median": float(np.median(walls["this"])),
            "ratio_median": float(np.median(ratios)),
            "ratio_ci90": median_ci90(ratios),
            "ratios": ratios,
        }
