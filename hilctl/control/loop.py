"""The intraoperative control loop (spec §1 steps 1–6, §6): one cycle per FBG frame.

Lifecycle (style.md §4): :meth:`ControlLoop.configure` → :meth:`activate` → cycles
(:meth:`on_bus` for CAN frames, :meth:`on_fbg` for each FBG frame, :meth:`on_tick` for time)
→ :meth:`deactivate`. Inside the loop a failure becomes a state (SAFE_STOP with a reason),
never an exception; a safe stop is never left by itself. That includes a failure of the
code itself: an unexpected exception from any part of a cycle (status decode, estimator,
reverse model, replan and identification, controller, encoder, recorder) is a safe stop
with the reason ``internal error: <type>: <message>``, its traceback in the log
(:meth:`internal_error`).

A cycle: validate the frame → curvatures → tip estimate (with the measured corrective force)
→ the measured cut path → the reverse model's F* toward δ_e → the removal rules → the
reference slew → the force controller → DriveCommand. δ_e is the model's prediction, from
the measured state, of the tip one look-ahead on under the replanned force. Every
``replan_mm`` of depth the tissue estimate is updated (:mod:`hilctl.core.identify`) and the
rest of the insertion is replanned from the measured state: a piecewise-constant force
until d_l2 that minimises the squared tip error at the remaining seeds and the final depth
(the model is linear in the force, so one forward run per segment gives every profile);
this anticipates the bevel's drift after d_l2 (spec §8). A replan runs one model run per
cycle, after the cycle's command is sent.
"""

from __future__ import annotations

import enum
import logging
import math
import traceback
from collections.abc import Callable, Iterator

import can
import numpy as np

from hilctl.config import HilctlConfig
from hilctl.control.recorder import Recorder
from hilctl.control.replanner import Replanner
from hilctl.core.fbg import CurvatureDecoder, TipEstimator, frame_fault
from hilctl.core.frames import WavelengthFrame
from hilctl.core.identify import TissueEstimate
from hilctl.core.needle import CutPath, ForceProfile, RitzModel, insert_from
from hilctl.core.pid import ForceController
from hilctl.core.planner import Plan
from hilctl.core.reverse import RemovalRules, ReverseModel
from hilctl.core.rl_apid import RlApid
from hilctl.core.supervisor import Inputs, Limits, Supervision, next_state
from hilctl.io.can_protocol import Codec, DriveFault, DriveState, EstopReason
from hilctl.io.drive_link import SOURCE_HILCTL, DriveLink

_CONSUMED = frozenset({"DriveStatus", "StageStatus", "HeartbeatFwsim", "EmergencyStop"})
_log = logging.getLogger("hilctl.control.loop")


class LoopState(enum.StrEnum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    SAFE_STOP = "safe_stop"
    DONE = "done"


class ControlLoop:
    def __init__(
        self,
        cfg: HilctlConfig,
        bus: can.BusABC,
        controller: ForceController,
        plan: Plan,
        codec: Codec | None = None,
        truth: Callable[[], float] | None = None,
        on_event: Callable[[str, dict[str, object]], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.bus = bus
        self.controller = controller
        self.plan = plan
        self.codec = codec or Codec.load()
        self.codec.on_fault = self._bus_fault  # a shared codec reports to its current loop
        self.truth = truth
        self.on_event = on_event
        self.state = LoopState.UNCONFIGURED
        self.stop_reason = ""
        self.faults: list[str] = []
        self.seed_errors_mm: list[float] = []
        self.seed_estimate_errors_mm: list[float] = []
        #: Called with every frame this loop sends or receives (a CAN trace), if set.
        self.trace: Callable[[can.Message], None] | None = None
        self.link = DriveLink()
        self._part = ""  # the part of the cycle running now, for an internal error's log
        self.limits = Limits(
            status_timeout_ms=cfg.can.status_timeout_ms,
            status_timeout_ticks=cfg.can.status_timeout_ms * cfg.drive.tick_hz / 1000.0,
            fbg_silence_cycles=cfg.loop.fbg_silence_cycles,
            bad_frames_to_stop=cfg.loop.fbg_bad_frames_to_stop,
            depth_limit_mm=cfg.insertion.depth_mm + cfg.loop.depth_margin_mm,
            force_limit_n=cfg.plan.max_force_n + cfg.loop.force_margin_n,
        )
        # The run's state, here rather than in configure, so that a failed configure still
        # leaves a loop whose figures can be read.
        rate = cfg.drive.tick_hz
        cycles = int(cfg.insertion.depth_mm / cfg.insertion.speed_mm_s * rate * 1.5) + 1000
        self.recorder = Recorder(cycles)
        self.depth_mm = 0.0
        self.force_n = 0.0
        self.drive_state = DriveState.DISABLED
        self.drive_faults = 0
        self.ticks = 0
        self.status_count = 0
        self.stage_count = 0
        self._last_status_tick = 0
        self._last_frame_tick = 0
        self._bad_frames_in_row = 0
        self._seeds = list(cfg.seeds.depths_mm)
        self._replan_at = 0.0
        self._job: Iterator[None] | None = None
        self._force_ref = 0.0
        self._last_cycle_tick = 0
        self.counters = {"fbg_frames": 0, "fbg_bad": 0, "replans": 0, "removed": 0}
        self.replanner: Replanner | None = None  # made in configure, with the model

    # ------------------------------------------------------------------ lifecycle
    def configure(self) -> None:
        """Build the models and warm every compiled kernel; INACTIVE after it. A failure is
        a safe stop (an internal error), never an exception."""
        try:
            self._configure()
        except Exception as err:
            self.internal_error("configure", err)

    def _configure(self) -> None:
        cfg = self.cfg
        self.model = RitzModel(cfg.needle_params())
        self.reverse = ReverseModel(
            self.model, RemovalRules(cfg.plan.max_force_n, cfg.plan.force_stop_depth_mm)
        )
        layout = cfg.fbg.layout()
        cal = cfg.fbg.calibration_per_mm
        self.decoder = CurvatureDecoder(layout, None if cal is None else np.asarray(cal))
        self.estimator = TipEstimator(
            layout,
            cfg.needle.flexural_rigidity_n_mm2,
            cfg.geometry.guide_to_tissue_mm,
            cfg.geometry.guide_to_force_mm,
        )
        self.layout = layout
        self.l0 = cfg.geometry.guide_to_tissue_mm
        self.cut = CutPath(self.l0, 0.0, capacity=4096)
        self.replanner = Replanner(cfg, self.model, self.l0)
        self._warm_up()
        # The first replan (from depth 0, ~13 model runs) here, where time does not count,
        # rather than in the first real-time cycle.
        self.counters["replans"] += 1
        for _ in self.replanner.job(0.0, self.cut, self.recorder):
            pass
        self._replan_at = cfg.loop.replan_mm
        self.controller.reset()
        self.state = LoopState.INACTIVE

    def activate(self) -> None:
        """Drive enabled, the stage started: ACTIVE. A loop that has stopped stays stopped."""
        if self.state == LoopState.SAFE_STOP:
            return
        if self.state != LoopState.INACTIVE:
            raise RuntimeError(f"activate() in state {self.state}")
        ins = self.cfg.insertion
        self._last_status_tick = self._last_frame_tick = self.ticks  # silence clocks start now
        self._send(*self.link.enable())
        self._send(*self.link.start_stage(ins.speed_mm_s, ins.depth_mm))
        self.state = LoopState.ACTIVE
        self._event("activated", {})

    def send_reset(self) -> None:
        """Before a run: drive disabled, then StageCommand Reset (a fresh needle track at
        depth 0). Only while inactive."""
        if self.state != LoopState.INACTIVE:
            raise RuntimeError(f"send_reset() in state {self.state}")
        self._send(*self.link.disable())
        self._send(*self.link.fresh_track())

    def deactivate(self) -> None:
        """Zero force, drive disabled, stage stopped. Idempotent."""
        self._send(*self.link.disable())
        self._send(*self.link.stop_stage(self.depth_mm))
        if self.state == LoopState.ACTIVE:
            self.state = LoopState.DONE
            self._event("done", {"depth_mm": self.depth_mm})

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
        self._send(*self.link.disable())
        self._send(*self.link.stop_stage(self.depth_mm))
        self._send(*self.link.estop(EstopReason.SUPERVISOR))
        self._event("safe_stop", {"reason": reason, "depth_mm": self.depth_mm})

    def internal_error(self, part: str, err: BaseException) -> None:
        """An unexpected exception from ``part`` of the loop: its traceback to the log, then a
        safe stop (``internal error: <type>: <message>``). Never raises."""
        reason = f"internal error: {type(err).__name__}: {err}"
        text = "".join(traceback.format_exception(err))
        if self.on_event is not None:
            self._event("internal_error", {"part": part, "error": reason, "traceback": text})
        else:
            _log.error("%s in %s\n%s", reason, part, text)
        if self.state in (LoopState.ACTIVE, LoopState.INACTIVE, LoopState.UNCONFIGURED):
            self.safe_stop(reason)
        elif reason not in self.faults:
            self.faults.append(reason)

    # ------------------------------------------------------------------ inputs
    def on_bus(self) -> None:
        """Drain the bus: statuses update the state, bad frames are counted."""
        while True:
            try:
                frame = self.bus.recv(0.0)
            except (can.CanError, OSError) as err:
                self._guard(f"bus error: {err}")
                return
            except Exception as err:
                self.internal_error("bus receive", err)
                return
            if frame is None:
                return
            self.handle_frame(frame)

    def handle_frame(self, frame: can.Message) -> None:
        """One received CAN frame (never raises)."""
        try:
            self._handle_frame(frame)
        except Exception as err:
            self.internal_error("status decode", err)

    def _handle_frame(self, frame: can.Message) -> None:
        if frame.is_error_frame:
            self.codec.receive(frame)  # counted
            self._guard("bus error frame")
            return
        name = self.codec.name_of(frame.arbitration_id)
        if name and name not in _CONSUMED:
            return  # our own frames, looped back by udp_multicast
        if self.trace is not None:
            self.trace(frame)
        decoded = self.codec.receive(frame)
        if decoded is None:
            return
        name, s = decoded
        if name == "DriveStatus":
            self._last_status_tick = self.ticks
            self.status_count += 1
            self.force_n = float(s["ForceN"])
            self.drive_state = DriveState(int(s["State"]))
            self.drive_faults = int(s["Faults"])
        elif name == "StageStatus":
            self.stage_count += 1
            self.depth_mm = float(s["DepthMm"])
        elif name == "EmergencyStop" and int(s["Source"]) != SOURCE_HILCTL:
            self._guard("emergency stop from the end effector")

    def set_clock(self, ticks: int) -> None:
        """Real time: the tick count before this instant's inputs (never goes back)."""
        self.ticks = max(self.ticks, ticks)

    def on_tick(self) -> None:
        """Time has advanced one tick (lockstep: one Sync sent; real time: 1 ms). Never
        raises."""
        self.ticks += 1
        if self.state != LoopState.ACTIVE:
            return
        try:
            self._supervise()
        except Exception as err:
            self.internal_error("supervisor", err)

    def _supervise(self) -> None:
        fault = f"{DriveFault(self.drive_faults)!r}" if self.drive_state == DriveState.FAULT else ""
        inputs = Inputs(
            "tick", self.ticks - self._last_status_tick, self.ticks - self._last_frame_tick, fault
        )
        _, reason = next_state(Supervision.RUNNING, inputs, self.limits)
        if reason:
            self.safe_stop(reason)

    def on_fbg(self, frame: WavelengthFrame) -> None:
        """One control cycle (never raises: a failure of any part is a safe stop)."""
        if self.state != LoopState.ACTIVE:
            return
        self._part = "frame check"
        try:
            self._cycle(frame)
        except Exception as err:
            self.internal_error(self._part, err)

    def _cycle(self, frame: WavelengthFrame) -> None:
        self._last_frame_tick = self.ticks
        self.counters["fbg_frames"] += 1
        why = frame_fault(frame.wavelengths_nm, self.layout, self.cfg.fbg.band_nm)
        if why:
            self.counters["fbg_bad"] += 1
            self._bad_frames_in_row += 1
        else:
            self._bad_frames_in_row = 0
        cfg = self.cfg
        d = self.depth_mm
        inputs = Inputs(
            "frame",
            frame_fault=why,
            frame_sequence=frame.sequence,
            bad_frames_in_row=self._bad_frames_in_row,
            depth_mm=d,
            force_n=self.force_n,
        )
        _, reason = next_state(Supervision.RUNNING, inputs, self.limits)
        if reason:
            self.safe_stop(reason)
        if reason or why:
            return  # a bad frame is no control input, stop or not
        self._part = "estimator"
        kx = self.decoder.curvature_x(frame.wavelengths_nm)
        tip = self.estimator.tip_x(self.l0 + d, kx, self.force_n)
        if self.l0 + d >= self.cut.last[0] + cfg.loop.cut_path_spacing_mm:
            self.cut.append(self.l0 + d, tip)
        if self._job is None and d >= self._replan_at:
            self._part = "replan"
            self._replan_at = d + cfg.loop.replan_mm
            self.counters["replans"] += 1
            assert self.replanner is not None  # configured
            self._job = self.replanner.job(d, self.cut, self.recorder)
        self._part = "reverse model"
        ahead = d + cfg.loop.lookahead_mm
        # δ_e: what the model predicts, from the measured state now, for the tip one
        # look-ahead on under the replanned force. Late in the insertion the tissue holds
        # the needle and the tip hardly answers a force at c2; a δ_e taken from a path
        # planned a millimetre ago then asks the reverse model for tens of newtons.
        assert self.replanner is not None  # configured
        replanned = self.replanner.force_n
        force_ahead = replanned if ahead <= cfg.plan.force_stop_depth_mm else 0.0
        try:
            _, raw = self.model.predict_and_reverse(self.l0 + ahead, self.cut, force_ahead)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            raw = math.nan  # a singular system: F* is removed (not_finite)
        ref = self.reverse.apply(raw, ahead)
        if ref.removal and ref.removal != "past_stop_depth":
            self.counters["removed"] += 1
        # The reference moves at most force_reference_slew_n_per_s (a step from −F to +F at
        # a segment of the replan made the force loop overshoot by ~20 %); a removal rule
        # acts at once.
        elapsed = max(self.ticks - self._last_cycle_tick, 1) / cfg.drive.tick_hz
        self._last_cycle_tick = self.ticks
        if ref.removal:
            self._force_ref = ref.force_n
        else:
            most = cfg.loop.force_reference_slew_n_per_s * elapsed
            self._force_ref += min(max(ref.force_n - self._force_ref, -most), most)
        self._part = "controller"
        u = self.controller.update(self._force_ref, self.force_n)
        tick = (frame.timestamp_ns // 1_000_000) & 0xFFFF
        self._send(*self.link.drive(u, tick))
        if self.state != LoopState.ACTIVE:
            return  # the command could not be sent: stopped
        self._part = "recorder"
        gains = (
            self.controller.gains
            if isinstance(self.controller, RlApid)
            else (math.nan, math.nan, math.nan)
        )
        true_tip = self.truth() if self.truth is not None else math.nan
        self.recorder.add(
            (
                self.ticks / cfg.drive.tick_hz,
                d,
                tip,
                true_tip,
                self.plan.tip_at(d),
                ref.raw_force_n,
                self._force_ref,
                self.force_n,
                u,
                float(gains[0]),
                float(gains[1]),
                float(gains[2]),
            )
        )
        if self._job is not None:  # after the command: one model run of a replan
            self._part = "replan"
            try:
                next(self._job)
            except StopIteration:
                self._job = None
        self._part = "seeds"
        while self._seeds and d >= self._seeds[0] - 1e-9:
            self._seeds.pop(0)
            lateral = cfg.seeds.lateral_mm
            self.seed_estimate_errors_mm.append(abs(tip - lateral))
            if self.truth is not None:
                self.seed_errors_mm.append(abs(true_tip - lateral))
        if d >= cfg.insertion.depth_mm - 1e-9:
            self.deactivate()

    # ------------------------------------------------------------------ internals
    def _warm_up(self) -> None:
        """Every compiled kernel of a cycle once, before the first real one: loading them
        from numba's cache takes tens of ms on first use, which in real time would be a
        silence long enough to stop the run."""
        lam0 = np.asarray(self.layout.center_wavelengths_nm, dtype=np.float64)
        frame_fault(lam0, self.layout, self.cfg.fbg.band_nm)
        kx = self.decoder.curvature_x(lam0)
        # The estimator's weights for every free length of the insertion, computed now
        # rather than one every 0.2 mm during it (~0.1 ms each).
        depth = self.cfg.insertion.depth_mm + self.cfg.loop.depth_margin_mm
        for d in np.arange(0.0, depth + 0.2, 0.2):
            self.estimator.tip_x(self.l0 + d, kx, 0.0)
        self.model.predict_and_reverse(self.l0 + 1.0, self.cut, 0.0)
        stop = self.cfg.plan.force_stop_depth_mm
        insert_from(self.model, self.cut, 0.0, 1.0, 0.5, ForceProfile(0.0, 0.0, stop), lam0[0])
        self.controller.update(0.0, 0.0)

    @property
    def tissue_estimate(self) -> TissueEstimate:
        """The tissue the model assumes now: the online estimate, else the nominal [tissue]."""
        if self.replanner is not None:
            return self.replanner.tissue_estimate
        t = self.cfg.tissue
        return TissueEstimate(t.stiffness_n_per_mm2, t.cutting_force_n, 0)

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
        if self.trace is not None:
            self.trace(msg)

    def _guard(self, reason: str) -> None:
        if self.state == LoopState.ACTIVE:
            self.safe_stop(reason)
        elif reason not in self.faults:
            self.faults.append(reason)

    def _bus_fault(self, kind: str, text: str) -> None:
        self._event("can_fault", {"kind": kind, "detail": text})

    def _event(self, name: str, fields: dict[str, object]) -> None:
        if self.on_event is None:
            return
        try:
            self.on_event(name, fields)
        except Exception:  # a failing log sink must not take the loop's safe state with it
            _log.exception("event sink failed on %s", name)
