"""The intraoperative control loop (spec §1 steps 1–6, §6): one cycle per FBG frame.

Lifecycle (style.md §4): :meth:`ControlLoop.configure` → :meth:`activate` → cycles
(:meth:`on_bus` for CAN frames, :meth:`on_fbg` for each FBG frame, :meth:`on_tick` for time)
→ :meth:`deactivate`. Inside the loop a failure becomes a state (SAFE_STOP with a reason),
never an exception; a safe stop is never left by itself. That includes a failure of the
code itself: an unexpected exception from any part of a cycle (status decode, estimator,
reverse model, replan and identification, controller, encoder, recorder) is a safe stop
with the reason ``internal error: <type>: <message>``, its traceback in the log
(:meth:`internal_error`).

The loop holds the lifecycle and the order of a cycle; its parts hold the rest:

- :mod:`~hilctl.control.status`: what the end effector's status frames say;
- :mod:`~hilctl.core.supervisor`: the stop rules, a pure table;
- :mod:`~hilctl.control.pipeline`: frame → tip → F* → reference, and the replan's schedule;
- the force controller (:mod:`hilctl.control.controllers`), or, for the drive's
  identification, the excitation (:mod:`hilctl.core.drive_excitation`), with the stage held
  still and the run over when the excitation is;
- :mod:`~hilctl.io.drive_link`: the commands, in the DBC's terms;
- :mod:`~hilctl.control.recorder`: the cycle's row and the seeds.

A cycle: validate the frame → tip estimate → reference → controller → DriveCommand →
record → one model run of a running replan → the seeds passed.

Whoever watches the run (its recording, its CAN trace, the daemon's status) is a
:class:`~hilctl.control.observer.RunObserver` passed in: it is told of every row, frame and
event, and the loop knows nothing else of it.
"""

from __future__ import annotations

import enum
import itertools
import math
from collections.abc import Callable, Mapping

import can

from hilctl.config import HilctlConfig
from hilctl.control.events import Events, EventSink
from hilctl.control.observer import Observers, RunObserver, failure_reason
from hilctl.control.pipeline import Pipeline
from hilctl.control.recorder import Recorder, SeedTally
from hilctl.control.status import EndEffectorStatus
from hilctl.core.drive_excitation import Excitation
from hilctl.core.frame_order import FrameOrder
from hilctl.core.frames import WavelengthFrame
from hilctl.core.identify import TissueEstimate
from hilctl.core.pid import ForceController
from hilctl.core.planner import Plan
from hilctl.core.rl_apid import RlApid
from hilctl.core.supervisor import Inputs, Limits, Supervision, next_state
from hilctl.io.drive_link import Command, DriveLink
from hilctl.io.protocol import Codec, EstopReason

_NO_GAINS = (math.nan, math.nan, math.nan)


def supervisor_limits(cfg: HilctlConfig) -> Limits:
    """The supervisor's thresholds from the config (``[can]``, ``[loop]``, ``[plan]``)."""
    return Limits(
        status_timeout_ms=cfg.can.status_timeout_ms,
        status_timeout_ticks=cfg.can.status_timeout_ms * cfg.drive.tick_hz / 1000.0,
        fbg_silence_cycles=cfg.loop.fbg_silence_cycles,
        bad_frames_to_stop=cfg.loop.fbg_bad_frames_to_stop,
        depth_limit_mm=cfg.insertion.depth_mm + cfg.loop.depth_margin_mm,
        force_limit_n=cfg.plan.max_force_n + cfg.loop.force_margin_n,
    )


class LoopState(enum.StrEnum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    SAFE_STOP = "safe_stop"
    DONE = "done"


#: The states in which an internal error is a safe stop (after DONE it is only noted).
_BEFORE_DONE = (LoopState.UNCONFIGURED, LoopState.INACTIVE, LoopState.ACTIVE)


class ControlLoop:
    def __init__(
        self,
        cfg: HilctlConfig,
        bus: can.BusABC,
        controller: ForceController,
        plan: Plan,
        codec: Codec | None = None,
        truth: Callable[[], float] | None = None,
        on_event: EventSink | None = None,
        observer: RunObserver | None = None,
    ) -> None:
        self.cfg, self.bus, self.controller, self.plan = cfg, bus, controller, plan
        #: The drive's identification: the stage held still, the setpoints the excitation's,
        #: the run over when it is (None: an insertion).
        self.excitation = controller if isinstance(controller, Excitation) else None
        self.codec = codec or Codec.load()
        self.observer = observer
        self._tick_hz = cfg.drive.tick_hz
        self.events = Events(on_event, self._observe_event if observer is not None else None)
        self.codec.on_fault = self.events.can_fault  # a shared codec reports to its loop
        self.truth = truth
        self.state = LoopState.UNCONFIGURED
        self.stop_reason = ""
        self.faults: list[str] = []
        self.link = DriveLink()
        self.limits = supervisor_limits(cfg)
        # The run's state, here rather than in configure, so that a failed configure still
        # leaves a loop whose figures can be read.
        rate = cfg.drive.tick_hz
        cycles = int(cfg.insertion.depth_mm / cfg.insertion.speed_mm_s * rate * 1.5) + 1000
        self.recorder = Recorder(cycles)
        self.seeds = SeedTally(list(cfg.seeds.depths_mm), cfg.seeds.lateral_mm)
        self.status = EndEffectorStatus()
        self.frame_order = FrameOrder()  # the FBG frames' sequence and timestamps
        self.pipeline: Pipeline | None = None  # made in configure
        self.ticks = 0
        self.counters = {"fbg_frames": 0, "fbg_bad": 0, "replans": 0, "removed": 0}
        self._last_frame_tick = self._last_cycle_tick = self._bad_frames_in_row = 0
        self._part = ""  # the part of the cycle running now, for an internal error's log

    # ------------------------------------------------------------------ lifecycle
    def configure(self) -> None:
        """Build the models, warm every compiled kernel and run the first replan (where
        time does not count); INACTIVE after it. A failure is a safe stop."""
        try:
            self.pipeline = Pipeline(self.cfg, self.plan)
            self.pipeline.warm_up(self.controller)
            self.counters["replans"] += self.pipeline.first_replan(self.recorder)
            self.controller.reset()
            self.state = LoopState.INACTIVE
        except Exception as err:
            self.internal_error("configure", err)

    def activate(self) -> None:
        """Drive enabled, the stage started: ACTIVE. A loop that has stopped stays stopped."""
        if self.state == LoopState.SAFE_STOP:
            return
        if self.state != LoopState.INACTIVE:
            raise RuntimeError(f"activate() in state {self.state}")
        ins = self.cfg.insertion
        self.status.drive_seen_tick = self._last_frame_tick = self.ticks  # silence from now
        if self.excitation is not None:
            self._send_all(self.link.hold(self.status.depth_mm))
        else:
            self._send_all(self.link.start(ins.speed_mm_s, ins.depth_mm))
        self.state = LoopState.ACTIVE
        self.events.emit("activated", {})

    def send_reset(self) -> None:
        """Before a run: drive disabled, then StageCommand Reset (a fresh needle track at
        depth 0). Only while inactive."""
        if self.state != LoopState.INACTIVE:
            raise RuntimeError(f"send_reset() in state {self.state}")
        self._send_all(self.link.reset())

    def deactivate(self) -> None:
        """Zero force, drive disabled, stage stopped. Idempotent."""
        self._send_all(self.link.stop(self.status.depth_mm))
        if self.state == LoopState.ACTIVE:
            self.state = LoopState.DONE
            self.events.emit("done", {"depth_mm": self.status.depth_mm})

    def safe_stop(self, reason: str) -> None:
        """Zero force, drive disabled, stage stopped, e-stop raised; latched."""
        if self.state == LoopState.SAFE_STOP:
            return
        self.stop_reason = reason
        self.faults.append(reason)
        # Latched before sending: if the bus itself has failed, the sends below fail too and
        # are recorded as faults, not taken for a new reason to stop (found on vcan0 going
        # down, where it recursed).
        self.state = LoopState.SAFE_STOP
        self._send_all(self.link.emergency_stop(self.status.depth_mm, EstopReason.SUPERVISOR))
        self.events.emit("safe_stop", {"reason": reason, "depth_mm": self.status.depth_mm})

    def internal_error(self, part: str, err: BaseException) -> None:
        """An unexpected exception from ``part`` of the loop: its traceback to the log, then a
        safe stop (``internal error: <type>: <message>``). Never raises."""
        reason = f"internal error: {type(err).__name__}: {err}"
        self.events.internal_error(part, reason, err)
        self._stop_or_note(reason, stop_in=_BEFORE_DONE)

    # ------------------------------------------------------------------ inputs
    def on_bus(self, most: int = 0) -> int:
        """Drain the bus: statuses update the state, bad frames are counted. ``most`` > 0:
        at most that many frames (real time: the rest wait for the next wake-up, so that a
        bus that does not run dry never holds up the next cycle); 0: every frame waiting
        (lockstep: a tick's frames are all there). Returns the number of frames taken."""
        for taken in itertools.count() if most <= 0 else range(most):
            try:
                frame = self.bus.recv(0.0)
            except (can.CanError, OSError) as err:
                self._guard(f"bus error: {err}")
                return taken
            except Exception as err:
                self.internal_error("bus receive", err)
                return taken
            if frame is None:
                return taken
            self.handle_frame(frame)
        return most

    def handle_frame(self, frame: can.Message) -> None:
        """One received CAN frame (never raises)."""
        observe = self._observe_rx if self.observer is not None else None
        try:
            if reason := self.status.receive(frame, self.codec, self.ticks, observe):
                self._guard(reason)
        except Exception as err:
            self.internal_error("status decode", err)

    def set_clock(self, ticks: int) -> None:
        """Real time: the tick count before this instant's inputs (never goes back)."""
        self.ticks = max(self.ticks, ticks)

    def on_tick(self) -> None:
        """Time has advanced one tick (lockstep: one Sync sent; real time: 1 ms); the
        silence rules. Never raises."""
        self.ticks += 1
        if self.state != LoopState.ACTIVE:
            return
        try:
            since_status = self.ticks - self.status.drive_seen_tick
            since_frame = self.ticks - self._last_frame_tick
            self._supervise(Inputs.tick(since_status, since_frame, self.status.drive_fault()))
        except Exception as err:
            self.internal_error("supervisor", err)

    def ask_identity(self) -> None:
        """An IdentityRequest: the end effector's answer is in the run's trace and status."""
        self._send("IdentityRequest", {})

    def send_sync(self, tick: int) -> None:
        """Lockstep: the Sync that advances the end effector one tick."""
        self._send("Sync", {"Tick": tick & 0xFFFFFFFF})

    def on_fbg(self, frame: WavelengthFrame) -> None:
        """One control cycle (never raises: a failure of any part is a safe stop)."""
        if self.observer is not None:
            try:
                self.observer.on_fbg(self.ticks / self._tick_hz, frame)
            except Exception as err:
                self._observer_failed("FBG frame", err)
        if self.state != LoopState.ACTIVE:
            return
        self._part = "frame check and estimator"
        try:
            self._cycle(frame)
        except Exception as err:
            self.internal_error(self._part, err)

    def _cycle(self, frame: WavelengthFrame) -> None:
        cfg, pipe, st = self.cfg, self.pipeline, self.status
        assert pipe is not None  # ACTIVE: configured
        self._last_frame_tick = self.ticks
        self.counters["fbg_frames"] += 1
        if out_of_order := self.frame_order.check(frame.sequence, frame.timestamp_ns):
            self.events.frame_fault(out_of_order)  # counted, said once a burst; still used
        elif self.frame_order.faults:
            self.events.frame_in_order()
        why, tip = pipe.measure(frame.wavelengths_nm, st.depth_mm, st.force_n)
        self.counters["fbg_bad"] += bool(why)
        self._bad_frames_in_row = self._bad_frames_in_row + 1 if why else 0
        d, bad_in_row = st.depth_mm, self._bad_frames_in_row
        inputs = Inputs.frame(why, frame.sequence, bad_in_row, d, st.force_n)
        if self._supervise(inputs) or why:
            return  # a bad frame is no control input, stop or not
        self._part = "replan"
        self.counters["replans"] += pipe.start_replan(d, self.recorder)
        self._part = "reverse model"
        elapsed = max(self.ticks - self._last_cycle_tick, 1) / cfg.drive.tick_hz
        self._last_cycle_tick = self.ticks
        ref = pipe.reference(d, elapsed)
        self.counters["removed"] += ref.removal not in ("", "past_stop_depth")
        self._part = "controller"
        u = self.controller.update(ref.force_n, st.force_n)
        self._send(*self.link.drive(u, (frame.timestamp_ns // 1_000_000) & 0xFFFF))
        if self.state != LoopState.ACTIVE:
            return  # the command could not be sent: stopped
        self._part = "recorder"
        c = self.controller
        gains = c.gains.tolist() if isinstance(c, RlApid) else _NO_GAINS  # 3 floats
        true_tip = self.truth() if self.truth is not None else math.nan
        t = self.ticks / cfg.drive.tick_hz
        planned = self.plan.tip_at(d)
        row = (t, d, tip, true_tip, planned, ref.raw_force_n, ref.force_n, st.force_n, u, *gains)
        self.recorder.add(row)
        if self.observer is not None:
            try:
                self.observer.on_cycle(row)
            except Exception as err:
                self._observer_failed("cycle", err)
        self._part = "replan"
        pipe.step_replan()  # after the command: one model run of a running replan
        self._part = "seeds"
        self.seeds.passed(d, tip, true_tip if self.truth is not None else None)
        if self.excitation is not None:
            over = self.excitation.finished
        else:
            over = d >= cfg.insertion.depth_mm - 1e-9
        if over:
            self.deactivate()

    # ------------------------------------------------------------------ internals
    @property
    def tissue_estimate(self) -> TissueEstimate:
        """The tissue the model assumes now: the online estimate, else the nominal [tissue]."""
        if self.pipeline is not None:
            return self.pipeline.replanner.tissue_estimate
        t = self.cfg.tissue
        return TissueEstimate(t.stiffness_n_per_mm2, t.cutting_force_n, 0)

    def _supervise(self, inputs: Inputs) -> str:
        _, reason = next_state(Supervision.RUNNING, inputs, self.limits)
        if reason:
            self.safe_stop(reason)
        return reason

    def _send_all(self, commands: list[Command]) -> None:
        for command in commands:
            self._send(*command)

    def _send(self, name: str, signals: dict[str, float]) -> None:
        try:
            msg = self.codec.encode(name, signals)
        except Exception as err:
            # A value the DBC cannot carry (a NaN command, a bug): the frame is not sent.
            self.internal_error(f"encoder ({name})", err)
            return
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as err:
            self._guard(f"bus error on send: {err}")
            return
        if self.observer is not None:
            msg.is_rx = False  # sent by hilctl
            try:
                self.observer.on_can(self.ticks / self._tick_hz, msg)
            except Exception as err:
                self._observer_failed("CAN frame", err)

    # ------------------------------------------------------------------ the observer
    def _observe_rx(self, msg: can.Message) -> None:
        if self.observer is not None:
            msg.is_rx = True
            try:
                self.observer.on_can(self.ticks / self._tick_hz, msg)
            except Exception as err:
                self._observer_failed("CAN frame", err)

    def _observe_event(self, name: str, fields: Mapping[str, object]) -> None:
        if self.observer is not None:
            try:
                self.observer.on_event(self.ticks / self._tick_hz, name, fields)
            except Exception as err:
                self._observer_failed("event", err)

    def _observer_failed(self, what: str, err: Exception) -> None:
        """An observer raised (its recording cannot go on): a safe stop with the reason. A
        fan-out (:class:`~hilctl.control.observer.Observers`) has dropped the one that
        raised and keeps the others, which record the stop; a single observer is dropped."""
        if not isinstance(self.observer, Observers):
            self.observer = None
        self._stop_or_note(failure_reason(err, what), stop_in=_BEFORE_DONE)

    def _guard(self, reason: str) -> None:
        self._stop_or_note(reason, stop_in=(LoopState.ACTIVE,))

    def _stop_or_note(self, reason: str, stop_in: tuple[LoopState, ...]) -> None:
        """A safe stop in the states ``stop_in``; in any other, the reason noted once."""
        if self.state in stop_in:
            self.safe_stop(reason)
        elif reason not in self.faults:
            self.faults.append(reason)
