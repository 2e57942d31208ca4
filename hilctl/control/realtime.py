"""One insertion in real time against an end effector (the rig, or firmware_sim with
``--clock realtime``): the daemon's run, and ``hilctl bench realtime``'s.

A single-threaded event loop on two descriptors, the CAN bus and the demodulator: it wakes
when either has data or when the next 1 ms tick is due. Each FBG frame is a control cycle
at once (:meth:`ControlLoop.on_fbg` sends the DriveCommand before the loop waits again);
status frames are drained first so that the cycle sees the newest force and depth.

Before the run a StageCommand with Reset asks the end effector for a fresh needle track at
depth 0 (firmware_sim: a new needle in fresh tissue). ``stop()`` is asked every iteration: a
reason (SIGTERM, an operator's abort) stops the run safely at once.
"""

from __future__ import annotations

import gc
import selectors
import time
from collections.abc import Callable
from typing import Any

import can

from hilctl.config import HilctlConfig
from hilctl.control.controllers import make_controller
from hilctl.control.figures import run_figures
from hilctl.control.loop import ControlLoop, LoopState
from hilctl.core.planner import Plan
from hilctl.errors import DeviceLostError
from hilctl.io.can_protocol import Codec
from hilctl.io.demodulators import Demodulator

#: How often (ticks) the caller's ``poll`` runs during an insertion: its control socket and
#: watchdog. 10 ms is well inside any watchdog and a human's patience.
POLL_TICKS = 10


def run_insertion(
    cfg: HilctlConfig,
    bus: can.BusABC,
    demod: Demodulator,
    controller: str,
    plan: Plan,
    *,
    stop: Callable[[], str] = lambda: "",
    poll: Callable[[], None] | None = None,
    trace: Callable[[can.Message], None] | None = None,
    keep: dict[str, Any] | None = None,
    on_event: Callable[[str, dict[str, object]], None] | None = None,
    max_seconds: float | None = None,
    codec: Codec | None = None,
) -> dict[str, Any]:
    """Run one planned insertion in real time; returns its figures (:func:`run_figures`).

    ``keep["loop"]`` receives the ControlLoop as soon as it exists, so that a caller can save
    what was recorded whatever happens. Never raises for a device problem, nor for an
    exception from ``poll``, ``stop`` or the loop's parts: each becomes the loop's stop
    reason (a safe stop). KeyboardInterrupt stops safely and is re-raised.

    ``codec``: a long-lived caller (the daemon) passes the same one to every run, so that the
    alive counters run on; a fresh codec's first frames would look like a counter jump to the
    end effector and be rejected.
    """
    loop = ControlLoop(
        cfg, bus, make_controller(cfg, controller), plan, codec=codec, on_event=on_event
    )
    loop.trace = trace
    if keep is not None:
        keep["loop"] = loop
    loop.configure()
    if loop.state == LoopState.SAFE_STOP:
        return run_figures(loop, 0.0)
    sel = selectors.DefaultSelector()
    for f in (bus.fileno(), demod.fileno()):
        if f >= 0:
            sel.register(f, selectors.EVENT_READ)
    period = 1.0 / cfg.drive.tick_hz
    # Everything alive now out of the cyclic collector's way: a full collection over a big
    # heap (numba, cantools, pytest...) is tens of ms, longer than the drive's watchdog.
    gc.collect()
    gc.freeze()
    late_ticks = 0
    skipped = 0
    t0 = time.monotonic()
    limit = max_seconds or (cfg.insertion.depth_mm / cfg.insertion.speed_mm_s * 1.5 + 10.0)
    try:
        try:
            reason = _fresh_track(cfg, loop, demod, sel, stop)
            if reason:
                loop.safe_stop(reason)
            else:
                loop.activate()
        except Exception as err:
            loop.internal_error("fresh track", err)
        t_run = time.monotonic()
        next_tick = t_run + period
        stopped_at: float | None = None
        polled = 0
        while True:
            try:
                timeout = next_tick - time.monotonic()
                if timeout > 0:
                    sel.select(timeout)
                # The tick count is the elapsed time. It is set before this instant's inputs
                # are handled and checked after them, so that a pause of this process (frames
                # waiting in the socket meanwhile) is not taken for silence of the end
                # effector.
                now = time.monotonic()
                elapsed = int((now - t_run) / period)
                late_ticks += max(0, elapsed - loop.ticks - 1)
                loop.set_clock(elapsed - 1)
                try:
                    frames = demod.read_available()
                except DeviceLostError as err:
                    loop.safe_stop(f"demodulator: {err}")
                    frames = []
                if frames:
                    # The newest frame is the cycle; older ones that piled up while this
                    # process was late are stale measurements (counted; missed cycles at the
                    # drive). The cycle runs before the bus is drained: the force and depth it
                    # uses are then up to one status period (1 ms) old, and the command goes
                    # out sooner.
                    skipped += len(frames) - 1
                    loop.on_fbg(frames[-1])
                loop.on_bus()
                if elapsed > loop.ticks:
                    loop.on_tick()
                next_tick = t_run + (elapsed + 1) * period
                why = stop()
                if why:
                    loop.safe_stop(why)
                if loop.state == LoopState.ACTIVE and now - t0 > limit:
                    loop.safe_stop(f"insertion did not finish within {limit:.0f} s")
                if loop.state != LoopState.ACTIVE:
                    stopped_at = stopped_at or now
                    if now - stopped_at >= cfg.daemon.after_stop_ms / 1000.0:
                        break
                polled += 1
                if poll is not None and polled >= POLL_TICKS:
                    polled = 0
                    poll()
            except Exception as err:
                # What the loop's own guards do not cover (the caller's poll or stop, the
                # demodulator's read): a safe stop; a second one after it ends the run.
                failed = loop.state == LoopState.SAFE_STOP and loop.stop_reason.startswith(
                    "internal error"
                )
                loop.internal_error("real-time run (poll, demodulator read)", err)
                if failed:
                    break
                stopped_at = stopped_at or time.monotonic()
    except BaseException:  # KeyboardInterrupt, SystemExit: stop safely, then unwind
        loop.safe_stop("interrupted")
        raise
    finally:
        sel.close()
    out = run_figures(loop, time.monotonic() - t0)
    out["late_ticks"] = late_ticks
    out["stale_frames_skipped"] = skipped
    return out


def _fresh_track(
    cfg: HilctlConfig,
    loop: ControlLoop,
    demod: Demodulator,
    sel: selectors.BaseSelector,
    stop: Callable[[], str],
) -> str:
    """StageCommand Reset (every 100 ms until seen), then a StageStatus at depth 0; ""
    or why not."""
    deadline = time.monotonic() + cfg.daemon.reset_timeout_ms / 1000.0
    seen = loop.status.stage_count
    resend = 0.0
    while time.monotonic() < deadline:
        if time.monotonic() >= resend:
            loop.send_reset()
            resend = time.monotonic() + 0.1
            seen = loop.status.stage_count
        why = stop()
        if why:
            return why
        sel.select(0.01)
        loop.on_bus()
        try:
            demod.read_available()  # frames before the run are not control input
        except DeviceLostError as err:
            return f"demodulator: {err}"
        if loop.status.stage_count > seen + 2 and loop.status.depth_mm <= 1e-6:
            return ""
    return (
        f"the end effector did not report a fresh track at depth 0 within "
        f"{cfg.daemon.reset_timeout_ms:g} ms (is firmware_sim / the rig running?)"
    )
