"""hilctl's side of the end effector's commands: every command the controller sends, as a
method that returns the DBC message's name and signals. The DBC's signal names, the limits
read from the DBC, and the e-stop's source and reasons live here and nowhere else; the loop
and the daemon send what these return (through their codec, which adds the E2E CRC and the
alive counter).

Commands, with what the end effector does (firmware_sim/node.py; the rig alike):

======================  ===================================================================
``drive(setpoint, t)``  DriveCommand Enable 1: pusher to ``setpoint_mm`` (position mode)
``disable()``           DriveCommand Enable 0: ramp to zero force and hold
``fault_reset()``       DriveCommand Enable 0 + FaultReset 1: clear the latched faults
                        (the operator's request only)
``start_stage(...)``    StageCommand Enable 1: advance at a speed to a target depth
``stop_stage(depth)``   StageCommand Enable 0: stop and hold (target clipped to the DBC)
``fresh_track()``       StageCommand Reset 1: a new needle track at depth 0 (drive disabled)
``estop(reason)``       EmergencyStop from hilctl
======================  ===================================================================

And the sequences a run sends, in order: :meth:`DriveLink.start` (enable, then the stage
started), :meth:`hold` (enable, the stage held: the drive's identification),
:meth:`stop` (disable, then the stage stopped where it is), :meth:`emergency_stop`
(:meth:`stop`, then the e-stop) and :meth:`reset` (disable, then a fresh track).
"""

from __future__ import annotations

import math
from typing import Any

from hilctl.dbc import signal_limits
from hilctl.io.protocol import EstopReason

#: EmergencyStop.Source of this controller (2: the end effector).
SOURCE_HILCTL = 1

Command = tuple[str, dict[str, Any]]


class DriveLink:
    """Builds the end effector's commands; stateless apart from the DBC's limits."""

    def __init__(self) -> None:
        self.depth_limits_mm = signal_limits("StageCommand", "TargetDepthMm")
        self.setpoint_limits_mm = signal_limits("DriveCommand", "SetpointMm")

    def drive(self, setpoint_mm: float, frame_tick: int = 0) -> Command:
        return "DriveCommand", {"Enable": 1, "SetpointMm": setpoint_mm, "FrameTick": frame_tick}

    def enable(self) -> Command:
        return "DriveCommand", {"Enable": 1, "SetpointMm": 0.0}

    def disable(self) -> Command:
        return "DriveCommand", {"Enable": 0, "SetpointMm": 0.0}

    def fault_reset(self) -> Command:
        return "DriveCommand", {"Enable": 0, "FaultReset": 1, "SetpointMm": 0.0}

    def start_stage(self, speed_mm_s: float, target_depth_mm: float) -> Command:
        return "StageCommand", {
            "Enable": 1,
            "Reset": 0,
            "SpeedMmS": speed_mm_s,
            "TargetDepthMm": target_depth_mm,
        }

    def stop_stage(self, depth_mm: float) -> Command:
        """Stop where the stage is: the target is ``depth_mm`` within the signal's range (a
        NaN depth, which no valid status carries, becomes the range's floor: stop at once
        either way)."""
        lo, hi = self.depth_limits_mm
        hold = min(max(depth_mm, lo), hi) if math.isfinite(depth_mm) else lo
        return "StageCommand", {"Enable": 0, "Reset": 0, "SpeedMmS": 0.0, "TargetDepthMm": hold}

    def fresh_track(self) -> Command:
        return "StageCommand", {"Enable": 0, "Reset": 1, "SpeedMmS": 0.0, "TargetDepthMm": 0.0}

    def estop(self, reason: EstopReason = EstopReason.SUPERVISOR) -> Command:
        return "EmergencyStop", {"Source": SOURCE_HILCTL, "Reason": int(reason)}

    # ------------------------------------------------------------------ sequences
    def start(self, speed_mm_s: float, target_depth_mm: float) -> list[Command]:
        return [self.enable(), self.start_stage(speed_mm_s, target_depth_mm)]

    def hold(self, depth_mm: float) -> list[Command]:
        """Enable, with the stage held where it is (the drive's identification)."""
        return [self.enable(), self.stop_stage(depth_mm)]

    def stop(self, depth_mm: float) -> list[Command]:
        return [self.disable(), self.stop_stage(depth_mm)]

    def emergency_stop(self, depth_mm: float, reason: EstopReason) -> list[Command]:
        return [*self.stop(depth_mm), self.estop(reason)]

    def reset(self) -> list[Command]:
        return [self.disable(), self.fresh_track()]
