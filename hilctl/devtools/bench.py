"""Benchmarks that print figures (DEVELOPERS.md: speed is measured, never asserted in tests)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from hilctl.config import HilctlConfig
from hilctl.core.needle import ForceProfile, RitzModel, insert
from hilctl.core.reverse import RemovalRules, ReverseModel
from hilctl.errors import HilctlError

#: Solves discarded before timing (JIT, caches, branch predictors).
WARMUP_SOLVES = 2000


def bench_model(cfg: HilctlConfig, solves: int = 20_000) -> dict[str, Any]:
    """Reverse-solve latency (building Φ included) and the time of one full insertion.

    The reverse solve is timed as the control loop calls it: the needle has been inserted to
    the force stop depth and each solve asks for a different target at the next 5 µm of depth.
    """
    params = cfg.needle_params()
    model = RitzModel(params)
    depth = cfg.plan.force_stop_depth_mm
    history = insert(model, depth, cfg.model.step_mm, ForceProfile())
    reverse = ReverseModel(model, RemovalRules(cfg.plan.max_force_n, depth + 1.0))
    targets = np.linspace(-1.0, 1.0, 97)
    cut = history.cut_path
    times = np.empty(solves)
    for k in range(WARMUP_SOLVES):
        reverse.reference(cut, depth + 0.005, float(targets[k % targets.size]))
    for k in range(solves):
        t0 = time.perf_counter_ns()
        reverse.reference(cut, depth + 0.005, float(targets[k % targets.size]))
        times[k] = time.perf_counter_ns() - t0
    us = times / 1e3

    profile = ForceProfile(-3.0, 10.0, cfg.plan.force_stop_depth_mm)
    insert(model, cfg.insertion.depth_mm, cfg.model.step_mm, profile)  # warm-up
    runs = []
    for _ in range(20):
        t0 = time.perf_counter_ns()
        insert(model, cfg.insertion.depth_mm, cfg.model.step_mm, profile)
        runs.append((time.perf_counter_ns() - t0) / 1e6)
    return {
        "n_modes": params.n_modes,
        "solves": solves,
        "reverse_solve_us_p50": float(np.percentile(us, 50)),
        "reverse_solve_us_p99": float(np.percentile(us, 99)),
        "reverse_solve_us_max": float(us.max()),
        "insertion_depth_mm": cfg.insertion.depth_mm,
        "insertion_step_mm": cfg.model.step_mm,
        "insertion_ms_median": float(np.median(runs)),
        "insertion_ms_max": float(np.max(runs)),
    }


def bench_controller(cfg: HilctlConfig, cycles: int = 100_000) -> dict[str, Any]:
    """Per-cycle update cost of each feedback controller, closed on the nominal drive.

    Only ``update()`` is timed; the drive plant ticks between updates, so that the
    controllers see realistic, noisy measurements.
    """
    from firmware_sim.drive import DriveParams, LinearDrive
    from hilctl.control.controllers import make_controller, needle_compliance_at_c2_mm_per_n

    compliance = needle_compliance_at_c2_mm_per_n(cfg)
    out: dict[str, Any] = {"cycles": cycles}
    for name in ("pid", "rl-apid"):
        ctl = make_controller(cfg, name)
        drive = LinearDrive(DriveParams(**cfg.drive.model_dump()), seed=0)
        y = 0.0
        times = np.empty(cycles)
        for k in range(WARMUP_SOLVES + cycles):
            ref = -3.0 if (k // 3000) % 2 else -1.0
            t0 = time.perf_counter_ns()
            u = ctl.update(ref, y)
            dt = time.perf_counter_ns() - t0
            if k >= WARMUP_SOLVES:
                times[k - WARMUP_SOLVES] = dt
            y = drive.tick(u, needle_compliance_mm_per_n=compliance)
        key = name.replace("-", "_")
        us = times / 1e3
        out[f"{key}_update_us_p50"] = float(np.percentile(us, 50))
        out[f"{key}_update_us_p99"] = float(np.percentile(us, 99))
        out[f"{key}_update_us_max"] = float(us.max())
    return out


def bench_fbg(cfg: HilctlConfig, frames: int = 20_000) -> dict[str, Any]:
    """Throughput of ``hilctl fbg decode``: frames on disk → tip deflections, end to end."""
    import tempfile
    from pathlib import Path

    from hilctl.core.fbg import wavelengths_nm
    from hilctl.core.frames import WavelengthFrame, encode_serial
    from hilctl.experiments.fbg_tools import decode_file

    layout = cfg.fbg.layout()
    rng = np.random.default_rng(0)
    g = layout.shape[1]
    blob = b"".join(
        encode_serial(
            WavelengthFrame(
                k,
                k * 1_000_000,
                wavelengths_nm(layout, rng.normal(0, 3e-4, g), rng.normal(0, 3e-5, g), 0.0, 15.0),
            )
        )
        for k in range(frames)
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.bin"
        path.write_bytes(blob)
        decode_file(cfg, path, cfg.insertion.depth_mm)  # warm-up
        t0 = time.perf_counter()
        result = decode_file(cfg, path, cfg.insertion.depth_mm)
        wall = time.perf_counter() - t0
    return {
        "frames": result["good_frames"],
        "seconds": wall,
        "decode_frames_per_s": result["good_frames"] / wall,
    }


def bench_lockstep(
    cfg: HilctlConfig, runs: int = 5, controller: str = "rl-apid", recording: bool = False
) -> dict[str, Any]:
    """Wall time of whole lockstep insertions (``hilctl simulate``'s path: both nodes, every
    frame through the codec, E2E and counters), after one warm-up run. The plan is made once,
    outside the timing, as a session does.

    ``recording``: each seed also run recorded to a ``run.mcap`` (:mod:`hilctl.recording`:
    the loop's rows, every CAN and FBG frame), the two alternating, so that both see the
    same hour of this machine; ``recording_cost_pct`` is the difference of the medians,
    ``recording_cost_pct_paired_median`` the median of each seed's pair (with a bootstrap
    90 % interval, ``recording_cost_pct_paired_ci90``), and ``recording_cost_cpu_pct`` the
    difference in the run process's CPU time. The pairs run in turn unrecorded first and
    recorded first (the order costs nothing on average), and each recorded run's file is
    finished before the next run starts (the recorder's work after a run would otherwise
    slow the next one): ``recording_finish_s_median`` is how long after its run a file was
    finished."""
    import tempfile
    from pathlib import Path

    from hilctl.experiments.simulate import nominal_plan, simulate

    plan = nominal_plan(cfg)
    simulate(cfg, controller, seed=0, plan=plan)  # JIT caches, imports
    walls, cpus, recorded, recorded_cpus, finish, cycles = [], [], [], [], [], 0
    with tempfile.TemporaryDirectory() as tmp:
        if recording:
            _recorded_run(cfg, controller, 0, plan, Path(tmp) / "warm-up")
        for seed in range(runs):
            for recorded_now in (False, True) if seed % 2 == 0 else (True, False):
                if recorded_now and not recording:
                    continue
                c0 = time.process_time()
                if recorded_now:
                    wall, lag = _recorded_run(cfg, controller, seed, plan, Path(tmp) / f"r{seed}")
                    recorded.append(wall)
                    finish.append(lag)
                    recorded_cpus.append(time.process_time() - c0)
                    continue
                out = simulate(cfg, controller, seed=seed, plan=plan)
                cpus.append(time.process_time() - c0)
                walls.append(float(out["wall_s"]))
                cycles = int(out["cycles"])
        if recording:
            from hilctl.recording import recorder

            recorder().close()  # every file finished before the directory goes
    w = np.asarray(walls)
    out = {
        "controller": controller,
        "runs": runs,
        "depth_mm": cfg.insertion.depth_mm,
        "cycles_per_run": cycles,
        "wall_s_median": float(np.median(w)),
        "wall_s_min": float(w.min()),
        "wall_s_max": float(w.max()),
        "cpu_s_median": float(np.median(cpus)),
        "us_per_cycle_median": float(np.median(w)) / max(cycles, 1) * 1e6,
        "wall_s_runs": [round(x, 3) for x in walls],
    }
    if recording:
        r = float(np.median(recorded))
        out["recorded_wall_s_median"] = r
        out["recorded_wall_s_runs"] = [round(x, 3) for x in recorded]
        out["recording_cost_pct"] = 100.0 * (r - out["wall_s_median"]) / out["wall_s_median"]
        # The same in the run's own CPU time, which a host's stall (time stolen from this
        # VM, another process on the core) moves less than the wall time; the recorder
        # process's own CPU is not in it.
        paired = np.array([100.0 * (b / a - 1.0) for a, b in zip(walls, recorded, strict=True)])
        out["recording_cost_pct_paired_median"] = float(np.median(paired))
        out["recording_cost_pct_paired_runs"] = [round(float(x), 1) for x in paired]
        out["recording_cost_pct_paired_ci90"] = _median_ci90(paired)
        out["recording_finish_s_median"] = float(np.median(finish))
        c = float(np.median(recorded_cpus))
        out["recorded_cpu_s_median"] = c
        out["recording_cost_cpu_pct"] = 100.0 * (c - out["cpu_s_median"]) / out["cpu_s_median"]
    return out


def _median_ci90(values: np.ndarray, resamples: int = 2000) -> list[float]:
    """A bootstrap 90 % interval of the median of ``values`` (percentiles of the medians of
    resamples; a fixed seed, so that the same figures give the same interval)."""
    rng = np.random.default_rng(0)
    medians = np.median(rng.choice(values, (resamples, len(values))), axis=1)
    return [round(float(q), 2) for q in np.percentile(medians, [5.0, 95.0])]


def _recorded_run(
    cfg: HilctlConfig, controller: str, seed: int, plan: Any, run_dir: Any
) -> tuple[float, float]:
    """One insertion recorded as a session records it (its CAN trace to the recording only:
    the ASC file is not what is measured); its wall time, and how long after the run its
    file was finished (waited for here)."""
    from hilctl.experiments.simulate import simulate
    from hilctl.recording import Recording, recorder

    run_dir.mkdir(parents=True)
    rec = Recording.start(recorder(), run_dir, cfg, plan, {"seed": str(seed)})
    keep: dict[str, Any] = {"attach": rec.attach}
    out = simulate(cfg, controller, seed=seed, plan=plan, can_trace=rec, keep=keep)
    t_end = time.perf_counter()
    rec.close()
    if not rec.process.sync():
        raise HilctlError(f"bench: the recording of seed {seed}: {rec.process.error}")
    return float(out["wall_s"]), time.perf_counter() - t_end
