"""The intraoperative control loop (spec §1 steps 1–6, §6): one cycle per FBG frame.

Lifecycle (style.md §4): :meth:`ControlLoop.configure` → :meth:`activate` → cycles
(:meth:`on_bus` for CAN frames, :meth:`on_fbg` for each FBG frame, :meth:`on_tick` for time)
→ :meth:`deactivate`. Inside the loop a failure becomes a state (SAFE_STOP with a reason),
never an exception; a safe stop is never left by itself.

A cycle: validate the frame → curvatures → tip estimate (with the measured corrective force)
→ the measured cut path → the reverse model's F* toward δ_e → the removal rules → the force
controller → DriveCommand. δ_e is the model's prediction, from the measured state, of the
tip one look-ahead on under the replanned force. Every ``replan_mm`` of depth
the rest of the insertion is replanned from the measured state: the model is linear in the
force, so two forward runs give the constant force until d_l2 that minimises the squared tip
error at the remaining seeds and the final depth; this anticipates the bevel's drift after
d_l2 (spec §8).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from hilctl.can_protocol import Codec, DriveFault, DriveState
from hilctl.config import HilctlConfig
from hilctl.core.fbg import CurvatureDecoder, TipEstimator, frame_fault
from hilctl.core.frames import WavelengthFrame
from hilctl.core.needle import CutPath, ForceProfile, RitzModel, insert_from
from hilctl.core.pid import ForceController
from hilctl.core.planner import Plan
from hilctl.core.reverse import RemovalRules, ReverseModel
from hilctl.core.rl_apid import RlApid

_CONSUMED = frozenset({"DriveStatus", "StageStatus", "HeartbeatFwsim", "EmergencyStop"})


class LoopState(enum.StrEnum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    SAFE_STOP = "safe_stop"
    DONE = "done"


COLUMNS = (
    "time_s",
    "depth_mm",
    "tip_estimate_mm",
    "tip_true_mm",
    "tip_planned_mm",
    "f_star_n",
    "force_reference_n",
    "force_measured_n",
    "command_mm",
    "k_i",
    "k_p",
    "k_d",
)


@dataclass
class Recorder:
    """Per-cycle data in preallocated arrays (grown by doubling if ever needed)."""

    capacity: int
    data: np.ndarray = field(init=False)
    n: int = 0

    def __post_init__(self) -> None:
        self.data = np.full((self.capacity, len(COLUMNS)), np.nan)

    def add(self, row: tuple[float, ...]) -> None:
        if self.n == self.data.shape[0]:
            self.data = np.vstack([self.data, np.full_like(self.data, np.nan)])
        self.data[self.n] = row
        self.n += 1

    def column(self, name: str) -> np.ndarray:
        return self.data[: self.n, COLUMNS.index(name)]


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

    # ------------------------------------------------------------------ lifecycle
    def configure(self) -> None:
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
        self._replan_depths = np.empty(0)
        self._replan_tips = np.empty(0)
        self._replan_force = 0.0
        self.counters = {"fbg_frames": 0, "fbg_bad": 0, "replans": 0, "removed": 0}
        self._warm_up()
        self.controller.reset()
        self.state = LoopState.INACTIVE

    def activate(self) -> None:
        if self.state != LoopState.INACTIVE:
            raise RuntimeError(f"activate() in state {self.state}")
        ins = self.cfg.insertion
        self._last_status_tick = self._last_frame_tick = self.ticks  # silence clocks start now
        self._send("DriveCommand", {"Enable": 1, "SetpointMm": 0.0})
        self._send(
            "StageCommand",
            {"Enable": 1, "Reset": 0, "SpeedMmS": ins.speed_mm_s, "TargetDepthMm": ins.depth_mm},
        )
        self.state = LoopState.ACTIVE
        self._event("activated", {})

    def send_reset(self) -> None:
        """Before a run: drive disabled, then StageCommand Reset (a fresh needle track at
        depth 0). Only while inactive."""
        if self.state != LoopState.INACTIVE:
            raise RuntimeError(f"send_reset() in state {self.state}")
        self._send("DriveCommand", {"Enable": 0, "SetpointMm": 0.0})
        self._send("StageCommand", {"Enable": 0, "Reset": 1, "SpeedMmS": 0.0, "TargetDepthMm": 0.0})

    def deactivate(self) -> None:
        """Zero force, drive disabled, stage stopped. Idempotent."""
        self._send("DriveCommand", {"Enable": 0, "SetpointMm": 0.0})
        self._send(
            "StageCommand",
            {"Enable": 0, "Reset": 0, "SpeedMmS": 0.0, "TargetDepthMm": self.depth_mm},
        )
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
        self._send("DriveCommand", {"Enable": 0, "SetpointMm": 0.0})
        self._send(
            "StageCommand",
            {"Enable": 0, "Reset": 0, "SpeedMmS": 0.0, "TargetDepthMm": min(self.depth_mm, 160.0)},
        )
        self._send("EmergencyStop", {"Source": 1, "Reason": 2})
        self._event("safe_stop", {"reason": reason, "depth_mm": self.depth_mm})

    # ------------------------------------------------------------------ inputs
    def on_bus(self) -> None:
        """Drain the bus: statuses update the state, bad frames are counted."""
        while True:
            try:
                frame = self.bus.recv(0.0)
            except (can.CanError, OSError) as err:
                self._guard(f"bus error: {err}")
                return
            if frame is None:
                return
            self.handle_frame(frame)

    def handle_frame(self, frame: can.Message) -> None:
        """One received CAN frame."""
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
        elif name == "EmergencyStop" and int(s["Source"]) != 1:
            self._guard("emergency stop from the end effector")

    def set_clock(self, ticks: int) -> None:
        """Real time: the tick count before this instant's inputs (never goes back)."""
        self.ticks = max(self.ticks, ticks)

    def on_tick(self) -> None:
        """Time has advanced one tick (lockstep: one Sync sent; real time: 1 ms)."""
        self.ticks += 1
        if self.state != LoopState.ACTIVE:
            return
        timeout_ticks = self.cfg.can.status_timeout_ms * self.cfg.drive.tick_hz / 1000.0
        if self.ticks - self._last_status_tick > timeout_ticks:
            self.safe_stop(f"no drive status for {self.cfg.can.status_timeout_ms:g} ms")
        elif self.ticks - self._last_frame_tick > self.cfg.loop.fbg_silence_cycles:
            self.safe_stop(f"no FBG frame for {self.cfg.loop.fbg_silence_cycles} cycles")
        elif self.drive_state == DriveState.FAULT:
            self.safe_stop(f"drive fault {DriveFault(self.drive_faults)!r}")

    def on_fbg(self, frame: WavelengthFrame) -> None:
        """One control cycle."""
        if self.state != LoopState.ACTIVE:
            return
        self._last_frame_tick = self.ticks
        self.counters["fbg_frames"] += 1
        why = frame_fault(frame.wavelengths_nm, self.layout, self.cfg.fbg.band_nm)
        if why:
            self.counters["fbg_bad"] += 1
            self._bad_frames_in_row += 1
            if self._bad_frames_in_row >= self.cfg.loop.fbg_bad_frames_to_stop:
                self.safe_stop(f"FBG frame {frame.sequence}: {why}")
            return
        self._bad_frames_in_row = 0
        cfg = self.cfg
        d = self.depth_mm
        if d > cfg.insertion.depth_mm + cfg.loop.depth_margin_mm:
            self.safe_stop(f"depth {d:.2f} mm beyond the limit")
            return
        if abs(self.force_n) > cfg.plan.max_force_n + cfg.loop.force_margin_n:
            self.safe_stop(f"measured force {self.force_n:+.2f} N beyond the limit")
            return
        kx = self.decoder.curvature_x(frame.wavelengths_nm)
        tip = self.estimator.tip_x(self.l0 + d, kx, self.force_n)
        if self.l0 + d >= self.cut.last[0] + cfg.loop.cut_path_spacing_mm:
            self.cut.append(self.l0 + d, tip)
        if d >= self._replan_at:
            self._replan(d)
        ahead = d + cfg.loop.lookahead_mm
        # δ_e: what the model predicts, from the measured state now, for the tip one
        # look-ahead on under the replanned force. Late in the insertion the tissue holds
        # the needle and the tip hardly answers a force at c2; a δ_e taken from a path
        # planned a millimetre ago then asks the reverse model for tens of newtons.
        force_ahead = self._replan_force if ahead <= cfg.plan.force_stop_depth_mm else 0.0
        try:
            _, raw = self.model.predict_and_reverse(self.l0 + ahead, self.cut, force_ahead)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            raw = math.nan  # a singular system: F* is removed (not_finite)
        ref = self.reverse.apply(raw, ahead)
        if ref.removal and ref.removal != "past_stop_depth":
            self.counters["removed"] += 1
        u = self.controller.update(ref.force_n, self.force_n)
        tick = (frame.timestamp_ns // 1_000_000) & 0xFFFF
        self._send("DriveCommand", {"Enable": 1, "SetpointMm": u, "FrameTick": tick})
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
                ref.force_n,
                self.force_n,
                u,
                float(gains[0]),
                float(gains[1]),
                float(gains[2]),
            )
        )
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

    def _replan(self, d: float) -> None:
        """Constant force from here to d_l2 minimising the tip error at the remaining seeds
        and the final depth, plus λF² (two forward runs: the model is linear in the force)."""
        cfg = self.cfg
        self.counters["replans"] += 1
        self._replan_at = d + cfg.loop.replan_mm
        stop = cfg.plan.force_stop_depth_mm
        final = cfg.insertion.depth_mm
        seeds = [s for s in cfg.seeds.depths_mm if s > d]
        goals = np.asarray(sorted({*seeds, final}))
        step = cfg.loop.replan_step_mm
        grid = np.arange(d, final + step, step)
        at = np.concatenate([goals, grid])
        base = insert_from(self.model, self.cut, d, final, step, ForceProfile(0.0, d, stop), at)
        unit = insert_from(self.model, self.cut, d, final, step, ForceProfile(1.0, d, stop), at)
        slope = unit - base
        g = goals.size
        lateral = cfg.seeds.lateral_mm
        weight = np.where(goals >= final - 1e-9, np.sqrt(cfg.loop.final_tip_weight), 1.0)
        base, slope = base.copy(), slope.copy()
        base[:g] = lateral + weight * (base[:g] - lateral)
        slope[:g] = weight * slope[:g]
        if d < stop:
            # Tikhonov: late in the insertion a force before d_l2 hardly moves the final tip
            # (the slope goes to 0 and changes sign near 48 mm nominally); unregularised, the
            # least squares then flips between ±limit from one replan to the next.
            lam = cfg.loop.replan_regularization_mm2_per_n2
            force = -float(
                np.dot(slope[:g], base[:g] - lateral) / (np.dot(slope[:g], slope[:g]) + lam)
            )
            limit = cfg.loop.replan_force_fraction * cfg.plan.max_force_n
            force = min(max(force, -limit), limit)
        else:
            force = 0.0
        self._replan_depths = grid
        self._replan_tips = base[g:] + force * slope[g:]  # the grid part is unweighted
        self._replan_force = force

    def _send(self, name: str, signals: dict[str, float]) -> None:
        msg = self.codec.encode(name, signals)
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
        if self.on_event is not None:
            self.on_event(name, fields)
