"""Benchmarks that print figures: the reverse model, the controllers, the FBG decoder. Speed
is measured here and in the other benches, never asserted in a test (a shared machine's
speed moves too much for that)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.drive import DriveParams, LinearDrive
from hilctl.config import HilctlConfig
from hilctl.control.controllers import make_controller, needle_compliance_at_c2_mm_per_n
from hilctl.core.fbg import wavelengths_nm
from hilctl.core.frames import WavelengthFrame, encode_serial
from hilctl.core.needle import ForceProfile, RitzModel, insert
from hilctl.core.reverse import RemovalRules, ReverseModel
from hilctl.experiments.fbg_tools import decode_file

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
