"""``hilctl simulate``: one closed-loop insertion against firmware_sim in lockstep (spec §7).

The plant node and the control loop share a lockstep CAN bus pair in this process
(:mod:`hilctl.io.lockstep_bus`) and take turns in one thread: the loop sends Sync, the node
ticks once and answers with its status frames, the loop runs its cycle on the FBG frame of
that tick and sends its DriveCommand. Every frame goes through cantools, E2E protection and
counter checks both ways: the real CAN code path, bit-for-bit reproducible from the seed.
"""

from __future__ import annotations

import contextlib
import gc
import math
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from firmware_sim.config import sim_config
from firmware_sim.node import SimNode
from firmware_sim.plant import EndEffectorPlant
from firmware_sim.scenario import plant_params
from hilctl.config import HilctlConfig
from hilctl.control.controllers import make_controller
from hilctl.control.figures import rms, run_figures
from hilctl.control.loop import ControlLoop, LoopState
from hilctl.control.observer import RunObserver
from hilctl.control.run import RunResult
from hilctl.core.frames import WavelengthFrame
from hilctl.core.needle import RitzModel
from hilctl.core.planner import Plan, make_plan
from hilctl.errors import DeviceLostError, LinkTimeoutError
from hilctl.experiments.fwsim_process import TIMEOUT_SCALE, FirmwareSim
from hilctl.io.bus import make_bus
from hilctl.io.demodulators import HyperionDemodulator
from hilctl.io.lockstep_bus import lockstep_pair

#: Ticks the simulation goes on after a stop, so that the drive's ramp to zero is seen.
AFTER_STOP_TICKS = 200
#: How often (ticks) ``simulate``'s ``poll`` runs.
POLL_TICKS = 20


def nominal_plan(cfg: HilctlConfig) -> Plan:
    return make_plan(
        RitzModel(cfg.needle_params()),
        cfg.insertion.depth_mm,
        cfg.model.step_mm,
        cfg.plan.plan_force_limit_n,
        cfg.plan.force_stop_depth_mm,
        cfg.plan.desired_offset_mm,
    )


def simulate(
    cfg: HilctlConfig,
    controller: str | None = None,
    seed: int = 0,
    plan: Plan | None = None,
) -> dict[str, Any]:
    """One lockstep insertion's figures: the spec §7 keys plus a few more (the README)."""
    return run_lockstep(cfg, controller, seed, plan).figures


def run_lockstep(
    cfg: HilctlConfig,
    controller: str | None = None,
    seed: int = 0,
    plan: Plan | None = None,
    *,
    observer: RunObserver | None = None,
    stop: Callable[[], str] | None = None,
    poll: Callable[[], None] | None = None,
) -> RunResult:
    """One lockstep insertion.

    ``[can] interface = "udp_multicast"`` or ``"socketcan"`` (vcan0, a real bus): firmware_sim
    runs as its own process (``python -m firmware_sim``), FBG frames come over its Hyperion
    stream on loopback TCP. Otherwise the node runs in this process on a lockstep bus pair.

    ``observer`` watches the run (its recording, its CAN trace). Every :data:`POLL_TICKS`
    ticks ``poll`` runs (the daemon's watchdog) and ``stop`` is asked: a reason stops the
    run safely (zero force, drive disabled; the drive's ramp is still simulated) and the
    result says it was interrupted. A KeyboardInterrupt stops it the same way and is
    re-raised.
    """
    name = controller or cfg.controller.name
    plan = plan or nominal_plan(cfg)
    if cfg.can.interface in ("udp_multicast", "socketcan"):
        return _run_process(cfg, name, seed, plan, observer)
    ctl_bus, sim_bus = lockstep_pair()
    frames: deque[WavelengthFrame] = deque()
    sim = sim_config(cfg)
    plant = EndEffectorPlant(plant_params(cfg, sim), cfg.fbg.layout(), seed=seed)
    node = SimNode(
        sim_bus,
        plant,
        frames.append,
        watchdog_ms=sim.end_effector.watchdog_ms,
        lockstep=True,
        seed_depths_mm=tuple(cfg.seeds.depths_mm),
    )
    loop = ControlLoop(
        cfg, ctl_bus, make_controller(cfg, name), plan, truth=plant.true_tip_mm, observer=observer
    )
    interrupted = False
    t0 = time.perf_counter()
    with objects_before_the_run_frozen():
        try:
            loop.configure()
            loop.activate()
            after = 0
            for tick in range(_max_ticks(cfg, loop)):
                try:
                    loop.send_sync(tick)
                    node.poll()
                    loop.on_bus()
                    loop.on_tick()
                    while frames:
                        loop.on_fbg(frames.popleft())
                    if tick % POLL_TICKS == 0:
                        if poll is not None:
                            poll()
                        why = stop() if stop is not None else ""
                        if why and not interrupted:
                            interrupted = True
                            loop.safe_stop(f"interrupted: {why}")
                except Exception as err:  # the loop's parts guard themselves; this is the rest
                    if loop.stop_reason.startswith("internal error"):
                        break  # a second failure: no more ticks
                    loop.internal_error("simulation (poll, plant)", err)
                after = _countdown(loop, after)
                if after > AFTER_STOP_TICKS:
                    break
            if loop.state == LoopState.ACTIVE:
                loop.safe_stop("insertion did not finish in time")
            final_true_tip = plant.true_tip_mm()
        except KeyboardInterrupt:
            loop.safe_stop("interrupted: SIGINT")
            for tick in range(AFTER_STOP_TICKS):  # let the drive see the stop and ramp down
                loop.send_sync(tick)
                node.poll()
                loop.on_bus()
                frames.clear()
            raise
        finally:
            ctl_bus.shutdown()
            node.close()
    wall = time.perf_counter() - t0
    figures = _summary(cfg, name, seed, loop, node, plan, final_true_tip, wall)
    return RunResult(figures, loop, interrupted)


#: How long firmware_sim may take to answer one Sync (s); scaled on an emulated machine.
SYNC_ANSWER_S = 2.0 * TIMEOUT_SCALE


def _max_ticks(cfg: HilctlConfig, loop: ControlLoop) -> int:
    """The ticks a lockstep run may take: its planned time (the insertion's, or the drive
    identification's excitation's) and a fifth, and 1 s."""
    if loop.excitation is not None:
        planned_s = loop.excitation.planned_s
    else:
        planned_s = cfg.insertion.depth_mm / cfg.insertion.speed_mm_s
    return int(planned_s * cfg.drive.tick_hz * 1.2) + 1000


@contextlib.contextmanager
def objects_before_the_run_frozen() -> Iterator[None]:
    """The objects that exist before a lockstep run (modules, caches, the plan) out of the
    cyclic collector's way while it runs (``gc.freeze``, as the real-time loop does at its
    start), given back after it: a collection in the run scans the run's own objects only,
    not every module and cache there is. Left alone where they are frozen already (the
    daemon freezes its own at start)."""
    if gc.get_freeze_count():
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def _run_process(
    cfg: HilctlConfig, name: str, seed: int, plan: Plan, observer: RunObserver | None
) -> RunResult:
    """firmware_sim as a subprocess on the configured bus (udp_multicast or socketcan), FBG
    over its Hyperion stream."""
    with FirmwareSim(cfg, "lockstep", seed) as sim:
        bus = make_bus(cfg.can)
        centers = np.asarray(cfg.fbg.center_wavelengths_nm, dtype=np.float64)
        demod = HyperionDemodulator(
            "127.0.0.1",
            cfg.demodulator.tcp_port,
            cfg.demodulator.hyperion_channels,
            centers,
            cfg.fbg.band_nm,
            SYNC_ANSWER_S,
        )
        loop = ControlLoop(cfg, bus, make_controller(cfg, name), plan, observer=observer)
        t0 = time.perf_counter()
        try:
            demod.open()
            loop.configure()
            loop.activate()
            after = 0
            for tick in range(_max_ticks(cfg, loop)):
                loop.send_sync(tick)
                try:
                    frame = demod.read_frame(SYNC_ANSWER_S)
                except (LinkTimeoutError, DeviceLostError) as err:
                    loop.safe_stop(f"firmware_sim: {err}")
                    break
                deadline = time.monotonic() + SYNC_ANSWER_S
                while (
                    loop.status.drive_count <= tick or loop.status.stage_count <= tick
                ) and time.monotonic() < deadline:
                    msg = bus.recv(0.05)
                    if msg is not None:
                        loop.handle_frame(msg)
                loop.on_bus()
                loop.on_tick()
                loop.on_fbg(frame)
                after = _countdown(loop, after)
                if after > AFTER_STOP_TICKS:
                    break
            if loop.state == LoopState.ACTIVE:
                loop.safe_stop("insertion did not finish in time")
        finally:
            wall = time.perf_counter() - t0
            demod.close()
            bus.shutdown()
    report = sim.report
    lateral = cfg.seeds.lateral_mm
    loop.seeds.true_errors_mm = [abs(t - lateral) for t in report.get("seed_tips_mm", [])]
    summary = _summary(cfg, name, seed, loop, None, plan, report.get("tip_mm", math.nan), wall)
    summary["firmware_sim"] = report
    return RunResult(summary, loop)


def _summary(
    cfg: HilctlConfig,
    name: str,
    seed: int,
    loop: ControlLoop,
    node: SimNode | None,
    plan: Plan,
    final_true_tip: float,
    wall_s: float,
) -> dict[str, Any]:
    """What every run has (:func:`run_figures`), and the simulator's truth beside it."""
    rec = loop.recorder
    est, true, planned = (
        rec.column(c) for c in ("tip_estimate_mm", "tip_true_mm", "tip_planned_mm")
    )
    figures = run_figures(loop, wall_s)
    return {
        "controller": name,
        "seed": seed,
        "tip_deflection_final_mm": float(final_true_tip),
        "tip_estimate_rms_error_mm": rms(est - true),
        "tip_tracking_rms_mm": rms(true - planned),
        # The whole track against the desired line τ, not only its end (issue 14).
        "tip_path_rms_mm": rms(true - cfg.plan.desired_offset_mm),
        "seed_errors_mm": loop.seeds.true_errors_mm,
        "seed_error_mean_mm": float(np.mean(loop.seeds.true_errors_mm))
        if loop.seeds.true_errors_mm
        else math.nan,
        **figures,
        "plan_force_n": plan.force_n,
        "plan_start_depth_mm": plan.start_depth_mm,
        "sim_watchdog_trips": node.stats.watchdog_trips if node is not None else None,
    }


def _countdown(loop: ControlLoop, after: int) -> int:
    """Ticks since the loop left ACTIVE (0 while it is active): the simulation runs on for
    AFTER_STOP_TICKS after a stop, so that the drive's ramp to zero is recorded."""
    return after + 1 if loop.state != LoopState.ACTIVE else 0


def with_overrides(cfg: HilctlConfig, **sections: dict[str, Any]) -> HilctlConfig:
    """A copy of ``cfg`` with some keys of some sections replaced (for tests and sessions)."""
    updates = {k: replace_model(getattr(cfg, k), v) for k, v in sections.items()}
    return cfg.model_copy(update=updates)


def replace_model(model: Any, values: dict[str, Any]) -> Any:
    """A section with some keys replaced: a model's copy, or (a simulator's section, which
    hilctl carries as written) the merged dict."""
    if isinstance(model, dict):
        return {**model, **values}
    return model.model_copy(update=values) if values else model


__all__ = ["nominal_plan", "plant_params", "run_lockstep", "simulate", "with_overrides"]
