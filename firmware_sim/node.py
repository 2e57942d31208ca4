"""The firmware_sim CAN node: the end effector behind the protocol of the DBC (spec §3, §5).

It consumes DriveCommand, StageCommand, EmergencyStop, HeartbeatHilctl, IdentityRequest and
(lockstep) Sync; it produces DriveStatus and StageStatus every tick, its heartbeat at the
DBC's period (HeartbeatFwsim's GenMsgCycleTime), FBG frames through ``fbg_sink`` (an
in-memory queue, a pty or a TCP server), and EndEffectorIdentity at boot and on request:
the protocol it speaks (its DBC's version and CRC-32) and a number drawn at each boot, by
which hilctl tells a reboot.

Its own safety, independent of hilctl's, as a real device has it:

* Command timeout (CiA 402's abort-connection reaction): while the drive is enabled or the
  stage moves, no valid DriveCommand for ``watchdog_ms`` latches COMM_TIMEOUT.
* Heartbeat consumer (CiA 301): from the first HeartbeatHilctl heard, silence for
  ``heartbeat_timeout_ms`` latches HEARTBEAT_LOST, whatever is moving. A heartbeat with
  State STOPPED (hilctl's clean exit) ends the monitoring until the next one.
* An EmergencyStop latches ESTOP.

A latched fault ramps the drive's setpoint to zero at ``RAMP_MM_S`` and stops the stage,
which holds where it is. It stays latched until a DriveCommand with Enable = 0 and
FaultReset = 1, which hilctl sends only on the operator's request: a Disable never clears
it, and neither does a track Reset.

Clock: ``lockstep`` advances one 1 ms tick per Sync frame (a whole session runs faster than
real time and reproducibly from its seed); otherwise :meth:`run_realtime` ticks at 1 kHz.
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from firmware_sim.faults import FaultInjector
from firmware_sim.latency import LatencyStamps
from firmware_sim.plant import EndEffectorPlant
from hilctl.core.frames import WavelengthFrame
from hilctl.dbc import ProtocolIdentity, dbc_text
from hilctl.io.protocol import Codec, DriveFault, DriveState, HeartbeatState, IdentityReason

#: The heartbeat's period where the DBC gives none (ms).
HEARTBEAT_MS = 100
#: Speed at which the setpoint returns to zero on a watchdog or e-stop (mm/s).
RAMP_MM_S = 20.0
_CONSUMED = frozenset(
    {"DriveCommand", "StageCommand", "EmergencyStop", "Sync", "HeartbeatHilctl", "IdentityRequest"}
)


@dataclass
class NodeStats:
    ticks: int = 0
    commands: int = 0
    watchdog_trips: int = 0
    heartbeat_trips: int = 0
    heartbeats: int = 0
    estops: int = 0
    resets: int = 0
    fault_resets: int = 0
    max_tick_late_s: float = 0.0  # real time: the worst lateness of a tick
    ticks_late_5: int = 0  # real time: ticks more than 5 periods late
    #: Real time, at the first COMM_TIMEOUT: how long (wall clock, ms) no valid DriveCommand
    #: had come, and the longest this node itself was held up (its worst tick lateness, ms)
    #: in that silence. This node sends no FBG frame while it is held up, so that no
    #: controller could answer then: the silence less the stall is the controller's own.
    trip_silence_ms: float | None = None
    trip_own_stall_ms: float | None = None
    #: CLOCK_MONOTONIC (system-wide) when an enabled drive was last disabled (by command or
    #: by a fault).
    disabled_at_monotonic: float | None = None
    #: ... and the last 64 such times, oldest first (a session's several runs).
    disables_at_monotonic: deque[float] = field(default_factory=lambda: deque(maxlen=64))
    first_zero_after_fault_tick: int | None = None  # when the ramp reached zero


class SimNode:
    def __init__(
        self,
        bus: can.BusABC,
        plant: EndEffectorPlant,
        fbg_sink: Callable[[WavelengthFrame], None],
        watchdog_ms: float = 20.0,
        heartbeat_timeout_ms: float = 300.0,
        lockstep: bool = True,
        codec: Codec | None = None,
        seed_depths_mm: tuple[float, ...] = (),
        plant_factory: Callable[[int], EndEffectorPlant] | None = None,
        injector: FaultInjector | None = None,
        identity: ProtocolIdentity | None = None,
        boot_id: int = 0,
    ) -> None:
        self.bus = bus
        self.plant = plant
        #: Makes the plant of the n-th fresh needle track (StageCommand Reset); None: refused.
        self.plant_factory = plant_factory
        self.fbg_sink = fbg_sink
        self.lockstep = lockstep
        self.codec = codec or Codec.load(strict=False)  # statuses clipped to the DBC
        self.watchdog_ticks = max(1, round(watchdog_ms / (plant.p.tick_s * 1000.0)))
        self.heartbeat_ticks = max(1, round(heartbeat_timeout_ms / (plant.p.tick_s * 1000.0)))
        period_ms = self.codec.message("HeartbeatFwsim").cycle_time or HEARTBEAT_MS
        self.heartbeat_every = max(1, round(period_ms / (plant.p.tick_s * 1000.0)))
        #: Ticks since hilctl's last heartbeat; None: not monitoring (none heard yet, or
        #: its last one said STOPPED).
        self._since_heartbeat: int | None = None
        self.stats = NodeStats()
        self.enabled = False
        self.faults = DriveFault(0)
        self.commanded_mm = 0.0
        self._since_command = 0
        # Real time (run_realtime): when the last valid DriveCommand came, this tick's
        # lateness and the worst since that command (s), for the watchdog trip's evidence.
        self._command_at: float | None = None
        self._tick_late_s = 0.0
        self._late_since_command_s = 0.0
        self._closed = False
        self._seed_depths = list(seed_depths_mm)
        self._all_seed_depths = tuple(seed_depths_mm)
        #: The true tip when the depth reached each seed depth (mm): the ground truth.
        self.seed_tips_mm: list[float] = []
        self.latency = LatencyStamps()
        #: ``[faults]``: what this end effector does wrong on purpose (None: nothing).
        self.injector = injector
        #: Who this end effector says it is: the protocol of its DBC, and this boot's number.
        self.identity = identity or ProtocolIdentity.of(dbc_text())
        self.boot_id = boot_id & 0xFF
        self._send_identity(IdentityReason.BOOT)

    # ------------------------------------------------------------------ receive
    def poll(self, timeout_s: float = 0.0) -> int:
        """Handle every frame waiting (up to ``timeout_s`` for the first); returns the number
        of ticks done (lockstep: one per Sync)."""
        ticks = 0
        frame = self.bus.recv(timeout_s)
        while frame is not None:
            ticks += self._handle(frame)
            frame = self.bus.recv(0.0)
        return ticks

    def _handle(self, frame: can.Message) -> int:
        name = self.codec.name_of(frame.arbitration_id)
        if name and name not in _CONSUMED:
            return 0  # someone else's frame (or our own, looped back)
        decoded = self.codec.receive(frame)
        if decoded is None:
            return 0
        name, s = decoded
        if name == "DriveCommand":
            if s["Enable"] and self.enabled:
                # In real time the frame's timestamp is its arrival (the kernel's receive
                # stamp on udp_multicast and SocketCAN): how long it waited for this node.
                arrived = None if self.lockstep else frame.timestamp
                self.latency.answered(int(s["FrameTick"]), arrived)
            self.stats.commands += 1
            self._since_command = 0
            if not self.lockstep:
                self._command_at = time.monotonic()
                self._late_since_command_s = 0.0
            if not s["Enable"]:
                if self.enabled:
                    self._disabled()
                    self.latency.pause()
                self.enabled = False
                self.commanded_mm = 0.0
                if s["FaultReset"] and self.faults:
                    self.stats.fault_resets += 1
                    self.faults = DriveFault(0)  # only the operator's explicit reset
            elif not self.faults:
                self.enabled = True
                self.commanded_mm = float(s["SetpointMm"])
        elif name == "StageCommand" and s["Reset"]:
            self._reset()
        elif name == "StageCommand":
            p = self.plant
            p.stage_enabled = bool(s["Enable"]) and not self.faults
            p.speed_mm_s = float(s["SpeedMmS"])
            p.target_depth_mm = float(s["TargetDepthMm"])
        elif name == "EmergencyStop":
            self.stats.estops += 1
            self._fault(DriveFault.ESTOP)
        elif name == "HeartbeatHilctl":
            self.stats.heartbeats += 1
            stopped = int(s["State"]) == HeartbeatState.STOPPED
            self._since_heartbeat = None if stopped else 0
        elif name == "IdentityRequest":
            self._send_identity(IdentityReason.REQUEST)
        elif name == "Sync" and self.lockstep:
            self.tick()
            return 1
        return 0

    def _disabled(self) -> None:
        """The enabled drive is disabled now (by command or by a fault): stamped."""
        now = time.monotonic()
        self.stats.disabled_at_monotonic = now
        self.stats.disables_at_monotonic.append(now)

    def _send_identity(self, reason: IdentityReason) -> None:
        self._send(
            "EndEffectorIdentity",
            {
                "Reason": int(reason),
                "ProtocolVersion": self.identity.version,
                "DbcCrc32": self.identity.crc32,
                "BootId": self.boot_id,
            },
        )

    def _reset(self) -> None:
        """A fresh needle track: a new plant at depth 0. Latched faults stay latched.
        Refused (ignored) while the drive is enabled, or without a plant factory."""
        if self.enabled or self.plant_factory is None:
            return
        self.stats.resets += 1
        self.plant = self.plant_factory(self.stats.resets)
        self.commanded_mm = 0.0
        self.latency.new_track()
        self._seed_depths = list(self._all_seed_depths)
        self.seed_tips_mm = []

    def _fault(self, fault: DriveFault) -> None:
        """Latch ``fault``: the drive ramps to zero, the stage stops and holds."""
        if not self.faults:
            self.stats.first_zero_after_fault_tick = None
        if self.enabled:
            self._disabled()
        self.faults |= fault
        self.enabled = False
        self.plant.stage_enabled = False

    # ------------------------------------------------------------------ tick
    def tick(self) -> None:
        p = self.plant
        self.stats.ticks += 1
        self._since_command += 1
        self._late_since_command_s = max(self._late_since_command_s, self._tick_late_s)
        moving = self.enabled or (p.stage_enabled and p.depth_mm < p.target_depth_mm)
        if moving and self._since_command > self.watchdog_ticks:
            self.stats.watchdog_trips += 1
            if self._command_at is not None and self.stats.trip_silence_ms is None:
                self.stats.trip_silence_ms = (time.monotonic() - self._command_at) * 1e3
                self.stats.trip_own_stall_ms = self._late_since_command_s * 1e3
            self._fault(DriveFault.COMM_TIMEOUT)
        if self._since_heartbeat is not None:
            self._since_heartbeat += 1
            if self._since_heartbeat > self.heartbeat_ticks:
                self.stats.heartbeat_trips += 1
                self._since_heartbeat = None  # latched once; monitoring resumes when heard
                self._fault(DriveFault.HEARTBEAT_LOST)
        if self.enabled:
            p.drive_setpoint_mm = self.commanded_mm
        else:  # ramp to zero force
            step = RAMP_MM_S * p.p.tick_s
            sp = p.drive_setpoint_mm
            p.drive_setpoint_mm = 0.0 if abs(sp) <= step else sp - step * (1 if sp > 0 else -1)
            if (
                p.drive_setpoint_mm == 0.0
                and self.faults
                and self.stats.first_zero_after_fault_tick is None
            ):
                self.stats.first_zero_after_fault_tick = self.stats.ticks
        inj = self.injector
        if inj is not None:
            p.fbg.temperature_offset_k = inj.temperature_offset_k()
        frames = p.tick()
        if inj is not None:
            inj.update(p.depth_mm, self.enabled)
            frames = [inj.frame(f) for f in frames]
            for extra in inj.extra_frames():
                with contextlib.suppress(can.CanError):
                    self.bus.send(extra)
        while self._seed_depths and p.depth_mm >= self._seed_depths[0] - 1e-9:
            self._seed_depths.pop(0)
            self.seed_tips_mm.append(p.true_tip_mm())
        state = (
            DriveState.FAULT
            if self.faults
            else DriveState.ENABLED
            if self.enabled
            else DriveState.RAMPING
            if p.drive_setpoint_mm
            else DriveState.DISABLED
        )
        self._send(
            "DriveStatus",
            {
                "State": int(state),
                "Faults": int(self.faults),
                "ForceN": min(max(p.load_cell_n, -FORCE_CLIP_N), FORCE_CLIP_N),
                "PositionMm": min(max(p.drive.position_mm, -POSITION_CLIP_MM), POSITION_CLIP_MM),
            },
        )
        stage_state = (
            3
            if self.faults
            else 2
            if p.depth_mm >= p.target_depth_mm > 0
            else 1
            if p.stage_enabled
            else 0
        )
        self._send(
            "StageStatus",
            {
                "State": stage_state,
                "DepthMm": min(max(p.depth_mm, -DEPTH_CLIP_MM), DEPTH_CLIP_MM),
                "SpeedMmS": p.speed_mm_s if p.stage_enabled else 0.0,
            },
        )
        if self.stats.ticks % self.heartbeat_every == 0:
            self._send("HeartbeatFwsim", {"State": int(state)})
        # The FBG frame goes out last: the statuses are on the bus before the cycle it starts
        # needs them, and nothing here delays receiving the command that answers it.
        for frame in frames:
            self.fbg_sink(frame)
            if self.enabled:
                self.latency.sent(frame.timestamp_ns // 1_000_000)

    def _send(self, name: str, signals: dict[str, float]) -> None:
        # A failed send is not retried: the controller's status watchdog sees the silence.
        msg = self.codec.encode(name, signals)
        try:
            if self.injector is None:
                self.bus.send(msg)
            else:
                for m in self.injector.outgoing(name, msg):
                    self.bus.send(m)
        except can.CanError:
            pass

    def run_realtime(self, stop: Callable[[], bool], tick_hz: float = 1000.0) -> None:
        """Tick at ``tick_hz`` on the monotonic clock, handling frames in between."""
        period = 1.0 / tick_hz
        due = time.monotonic()
        while not stop():
            self.poll(max(0.0, due - time.monotonic()))
            now = time.monotonic()
            if now >= due:
                late = now - due
                self.stats.max_tick_late_s = max(self.stats.max_tick_late_s, late)
                if late > 5 * period:
                    self.stats.ticks_late_5 += 1
                self._tick_late_s = late
                self.tick()
                due += period

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.bus.shutdown()


#: What the status frames carry, clipped just inside the DBC's ranges (±32 N, ±80 mm, 160 mm).
FORCE_CLIP_N = 32.0 - 1e-3
POSITION_CLIP_MM = 80.0 - 1e-3
DEPTH_CLIP_MM = 160.0 - 1e-3
