"""One insertion in real time against an end effector (the rig, or firmware_sim with
``--clock realtime``): the daemon's run, and ``hilctl bench realtime``'s.

A single-threaded event loop on two descriptors, the CAN bus and the demodulator: it wakes
when either has data or when the next 1 ms tick is due. Each FBG frame is a control cycle
at once (:meth:`ControlLoop.on_fbg` sends the DriveCommand before the loop waits again);
status frames are drained first so that the cycle sees the newest force and depth.

Before the run a StageCommand with Reset asks the end effector for a fresh needle track at
depth 0 (firmware_sim: a new needle in fresh tissue). ``stop()`` is asked every iteration: a
reason (SIGTERM, an operator's abort) stops the run safely at once.

Overruns, as ros2_control's controller manager and LinuxCNC treat them: when this process
falls behind (its own cycle, a stall of the host), the loop skips ahead to the present
without catch-up cycles. It takes the newest FBG frame and counts the ones that waited behind
it as late frames, counts the wake-up as an overrun, and warns at most once a second with
the counts (an ``overrun`` event). It does not stop for that. Its own stop rule is a budget in
milliseconds, ``[loop] overrun_budget_ms``: no FBG frame to act on for that long. The end
effector's watchdogs are the hard stop: a pause longer than its ``watchdog_ms`` trips it,
and the loop stops on the fault the drive then reports. The counts are in the run's figures
(``overruns``, ``late_frames``, ``late_ticks``) and live in :class:`Overruns`.

Each wake-up takes at most :data:`BUS_FRAMES_PER_WAKE` frames off the bus: a bus that
does not run dry (a babbling node, a host too slow to keep up) delays the statuses, never
the next cycle's command.

Every wait is ``select()``: epoll (``selectors.DefaultSelector``) rounds a sub-millisecond
timeout up to a whole millisecond, which would make the 1 ms tick late by up to a period.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import select
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from hilctl.config import HilctlConfig
from hilctl.control.controllers import make_controller
from hilctl.control.figures import run_figures
from hilctl.control.loop import ControlLoop, LoopState
from hilctl.control.observer import RunObserver
from hilctl.control.run import RunResult
from hilctl.core.planner import Plan
from hilctl.errors import DeviceLostError
from hilctl.io.demodulators import Demodulator
from hilctl.io.protocol import Codec

#: How often (ticks) the caller's ``poll`` runs during an insertion: its control socket and
#: watchdog. 10 ms is well inside any watchdog and a human's patience.
POLL_TICKS = 10
#: At most one overrun warning per this many seconds.
WARN_PERIOD_S = 1.0
#: A replan's model steps per cycle in real time (hilctl.control.replanner.Replanner.job):
#: a small share of a cycle, where a whole model run could take most of one, so that the
#: next frame never waits behind a replan. A replan then spreads over a few tens of cycles,
#: a small fraction of a millimetre of depth.
REPLAN_STEPS_PER_CYCLE = 24
#: At most this many CAN frames are taken off the bus per wake-up (about three arrive a
#: millisecond: DriveStatus, StageStatus, the loop's own DriveCommand looped back). The rest
#: wait for the next wake-up, which comes at once while the socket is readable. An
#: unbounded drain never returns while frames come faster than it takes them (a babbling
#: node, or a host in a slow spell): no command goes out meanwhile, and the drive's
#: watchdog trips.
BUS_FRAMES_PER_WAKE = 8
#: The most CAN frames the catch-up before a run (:func:`_catch_up`) takes off the bus: more
#: than a receive buffer holds, so that only a bus that never runs dry (a babbling node)
#: ends it there.
CATCH_UP_FRAMES = 20_000


@dataclass
class Overruns:
    """The run's lateness, and its rate-limited warning (an ``overrun`` event)."""

    overruns: int = 0  # wake-ups more than one period after the tick was due
    late_ticks: int = 0  # the periods those skipped
    late_frames: int = 0  # FBG frames that waited behind a newer one (not acted on)
    longest_ms: float = 0.0  # the longest lateness of a wake-up
    #: The loop thread's CPU time from the wake-up before the longest overrun to it: near
    #: the overrun's length if the loop's own work made it late, near nothing if the
    #: thread was held off its core (a stall of the host, or preemption).
    longest_cpu_ms: float = 0.0
    _warned: tuple[int, int] = (0, 0)
    _warned_at: float = -math.inf

    def woke(self, skipped_ticks: int, late_s: float, cpu_s: float = 0.0) -> None:
        """A wake-up ``late_s`` after its tick was due, ``skipped_ticks`` periods late;
        ``cpu_s``: the thread's CPU time since the wake-up before."""
        if skipped_ticks > 0:
            self.overruns += 1
            self.late_ticks += skipped_ticks
            if late_s * 1e3 > self.longest_ms:
                self.longest_ms, self.longest_cpu_ms = late_s * 1e3, cpu_s * 1e3

    def warning(self, now: float) -> dict[str, object] | None:
        """The warning's fields if there is news and none was given in the last second."""
        counts = (self.overruns, self.late_frames)
        if counts == self._warned or now - self._warned_at < WARN_PERIOD_S:
            return None
        new = (counts[0] - self._warned[0], counts[1] - self._warned[1])
        self._warned, self._warned_at = counts, now
        return {
            "overruns": self.overruns,
            "late_frames": self.late_frames,
            "new_overruns": new[0],
            "new_late_frames": new[1],
            "longest_ms": round(self.longest_ms, 2),
        }

    def as_dict(self) -> dict[str, object]:
        return {
            "overruns": self.overruns,
            "late_ticks": self.late_ticks,
            "late_frames": self.late_frames,
            "longest_overrun_ms": round(self.longest_ms, 3),
            "longest_overrun_cpu_ms": round(self.longest_cpu_ms, 3),
        }


def run_insertion(
    cfg: HilctlConfig,
    bus: can.BusABC,
    demod: Demodulator,
    controller: str,
    plan: Plan,
    *,
    stop: Callable[[], str] = lambda: "",
    poll: Callable[[], None] | None = None,
    observer: RunObserver | None = None,
    on_event: Callable[[str, dict[str, object]], None] | None = None,
    max_seconds: float | None = None,
    codec: Codec | None = None,
) -> RunResult:
    """Run one planned insertion in real time; its figures are :func:`run_figures`' and the
    lateness (:class:`Overruns`).

    Never raises for a device problem, nor for an exception from ``poll``, ``stop`` or the
    loop's parts: each becomes the loop's stop reason (a safe stop). A reason from ``stop``
    (the operator, a signal) stops it safely and the result says it was interrupted.
    KeyboardInterrupt stops safely and is re-raised.

    ``codec``: a long-lived caller (the daemon) passes the same one to every run, so that the
    alive counters run on; a fresh codec's first frames would look like a counter jump to the
    end effector and be rejected.
    """
    loop = ControlLoop(
        cfg,
        bus,
        make_controller(cfg, controller),
        plan,
        codec=codec,
        on_event=on_event,
        observer=observer,
    )
    # Real time: the FBG silence rule is the overrun budget in milliseconds.
    budget = math.ceil(cfg.loop.overrun_budget_ms * cfg.drive.tick_hz / 1000.0)
    loop.limits = dataclasses.replace(loop.limits, fbg_silence_cycles=budget)
    lateness = Overruns()
    interrupted = False
    loop.configure()
    if loop.state == LoopState.SAFE_STOP:
        return RunResult({**run_figures(loop, 0.0), **lateness.as_dict()}, loop)
    if loop.pipeline is not None:
        loop.pipeline.replan_steps_per_cycle = REPLAN_STEPS_PER_CYCLE
    # A source without a descriptor (-1) is read every time; a lost demodulator's (None) is
    # no longer waited on (select() refuses a closed descriptor).
    bus_fd = bus.fileno()
    demod_fd: int | None = demod.fileno()
    fds = [f for f in (bus_fd, demod_fd) if f is not None and f >= 0]
    period = 1.0 / cfg.drive.tick_hz
    # Everything alive now out of the cyclic collector's way: a full collection over a big
    # heap (numba, cantools, pytest...) is tens of ms, longer than the drive's watchdog.
    # Given back after the run; where it was frozen already (the daemon freezes what it
    # has at start), frozen again once the garbage of the run, and of what was alive at its
    # start, is collected: frozen objects are never collected, so that what one run froze
    # and later let go (a session's objects) would otherwise stay for the daemon's life.
    frozen_before = gc.get_freeze_count() > 0
    gc.collect()
    gc.freeze()
    t0 = time.monotonic()
    if loop.excitation is not None:  # the drive's identification
        planned_s = loop.excitation.planned_s
    else:
        planned_s = cfg.insertion.depth_mm / cfg.insertion.speed_mm_s
    limit = max_seconds or (planned_s * 1.5 + 10.0)
    try:
        try:
            reason, asked = _fresh_track(cfg, loop, demod, fds, stop)
            if reason:
                interrupted = asked
                loop.safe_stop(f"interrupted: {reason}" if asked else reason)
            else:
                loop.activate()
                demod.read_available()  # what came before the activation is no cycle
        except DeviceLostError as err:
            loop.safe_stop(f"demodulator: {err}")
            fds, demod_fd = [f for f in fds if f != demod_fd], None
        except Exception as err:
            loop.internal_error("fresh track", err)
        t_run = time.monotonic()
        next_tick = t_run + period
        cpu_before = time.thread_time()
        stopped_at: float | None = None
        polled = 0
        while True:
            try:
                # Only what is ready is read: a read of an idle source is a system call and,
                # for the demodulator's socket, an exception. Late (no time left), both are.
                timeout = next_tick - time.monotonic()
                ready = select.select(fds, [], [], timeout)[0] if timeout > 0 else fds
                # The tick count is the elapsed time. It is set before this instant's inputs
                # are handled and checked after them, so that a pause of this process (frames
                # waiting in the socket meanwhile) is not taken for silence of the end
                # effector.
                now, cpu = time.monotonic(), time.thread_time()
                elapsed = int((now - t_run) / period)
                lateness.woke(elapsed - loop.ticks - 1, now - next_tick, cpu - cpu_before)
                cpu_before = cpu
                loop.set_clock(elapsed - 1)
                frames = []
                if demod_fd is not None and (demod_fd < 0 or demod_fd in ready):
                    try:
                        frames = demod.read_available()
                    except DeviceLostError as err:
                        loop.safe_stop(f"demodulator: {err}")
                        fds = [f for f in fds if f != demod_fd]
                        demod_fd = None
                if frames:
                    # The newest frame is the cycle; older ones that piled up while this
                    # process was late are stale measurements (counted; missed cycles at the
                    # drive). The cycle runs before the bus is drained: the force and depth it
                    # uses are then up to one status period (1 ms) old, and the command goes
                    # out sooner.
                    lateness.late_frames += len(frames) - 1
                    loop.on_fbg(frames[-1])
                if bus_fd < 0 or bus_fd in ready:
                    loop.on_bus(BUS_FRAMES_PER_WAKE)
                if elapsed > loop.ticks:
                    loop.on_tick()
                next_tick = t_run + (elapsed + 1) * period
                why = stop()
                if why and loop.state == LoopState.ACTIVE:
                    interrupted = True
                    loop.safe_stop(f"interrupted: {why}")
                elif why:
                    loop.safe_stop(why)
                if warning := lateness.warning(now):
                    loop.events.emit("overrun", warning)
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
                # demodulator's read, the wait): a safe stop; one more once stopped ends the
                # run (it would only repeat).
                failed = loop.state == LoopState.SAFE_STOP
                loop.internal_error("real-time run (poll, demodulator read)", err)
                if failed:
                    break
                stopped_at = stopped_at or time.monotonic()
    except BaseException:  # KeyboardInterrupt, SystemExit: stop safely, then unwind
        loop.safe_stop("interrupted")
        raise
    finally:
        gc.unfreeze()
        if frozen_before:
            gc.collect()
            gc.freeze()
    out = run_figures(loop, time.monotonic() - t0)
    out.update(lateness.as_dict())
    return RunResult(out, loop, interrupted)


def _catch_up(loop: ControlLoop, demod: Demodulator, deadline: float) -> None:
    """What the bus and the demodulator held while the run was being configured, read now
    and set aside: the statuses bring the end effector's view up to date, the FBG frames
    are no control input. Configuring takes seconds on the first run after an install,
    while numba compiles the kernels and caches them. Left to the run, the stale statuses
    would be read a few a cycle for tens of cycles and pass for the fresh track's, and the
    FBG backlog (10⁴ frames) would be decoded after the drive is enabled: a silence of the
    commands longer than its watchdog."""
    taken = 0
    while time.monotonic() < deadline:
        bus_behind = taken < CATCH_UP_FRAMES
        if bus_behind:
            n = loop.on_bus(BUS_FRAMES_PER_WAKE)
            taken += n
            bus_behind = n == BUS_FRAMES_PER_WAKE
        # Caught up once a read finds no more than the frame or so that came meanwhile.
        if len(demod.read_available()) <= 1 and not bus_behind:
            return


def _fresh_track(
    cfg: HilctlConfig,
    loop: ControlLoop,
    demod: Demodulator,
    fds: list[int],
    stop: Callable[[], str],
) -> tuple[str, bool]:
    """StageCommand Reset (every 100 ms until seen), then a StageStatus at depth 0: ("",
    False), or why not and whether it was ``stop`` that said so."""
    deadline = time.monotonic() + cfg.daemon.reset_timeout_ms / 1000.0
    try:
        _catch_up(loop, demod, deadline)
    except DeviceLostError as err:
        return f"demodulator: {err}", False
    seen = loop.status.stage_count
    loop.ask_identity()  # who the run is against, in its trace and its figures
    resend = 0.0
    while time.monotonic() < deadline:
        if time.monotonic() >= resend:
            loop.send_reset()
            resend = time.monotonic() + 0.1
            seen = loop.status.stage_count
        why = stop()
        if why:
            return why, True
        select.select(fds, [], [], 0.01)
        loop.on_bus(BUS_FRAMES_PER_WAKE)
        try:
            demod.read_available()  # frames before the run are not control input
        except DeviceLostError as err:
            return f"demodulator: {err}", False
        if loop.status.stage_count > seen + 2 and loop.status.depth_mm <= 1e-6:
            return "", False
    return (
        f"the end effector did not report a fresh track at depth 0 within "
        f"{cfg.daemon.reset_timeout_ms:g} ms (is firmware_sim / the rig running?)"
    ), False
