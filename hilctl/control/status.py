"""The end effector as the loop sees it: what its last status frames said, and when.

DriveStatus carries the load cell's force, the drive's state and its latched faults;
StageStatus the insertion depth; an EmergencyStop from the end effector is a reason to stop.
Times are loop ticks (lockstep: Syncs sent; real time: milliseconds), so that the
supervisor's silence rule reads the same in both clocks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can

from hilctl.io import can_errors
from hilctl.io.drive_link import SOURCE_HILCTL
from hilctl.io.identity import EndEffectorIdentity
from hilctl.io.protocol import Codec, DriveFault, DriveState

#: The messages the loop acts on; every other frame on the bus (its own, looped back by
#: udp_multicast, and Sync) is dropped before it is decoded.
CONSUMED = frozenset(
    {"DriveStatus", "StageStatus", "HeartbeatFwsim", "EmergencyStop", "EndEffectorIdentity"}
)


#: DriveStatus.State's values (the codec refuses one its DBC value table does not list).
_DRIVE_STATES = {int(s): s for s in DriveState}


@dataclass
class EndEffectorStatus:
    depth_mm: float = 0.0
    force_n: float = 0.0
    drive_state: DriveState = DriveState.DISABLED
    drive_faults: int = 0
    drive_count: int = 0  # DriveStatus frames accepted
    stage_count: int = 0  # StageStatus frames accepted
    drive_seen_tick: int = 0  # the tick of the last DriveStatus
    #: What the end effector last said of itself (EndEffectorIdentity): its protocol and
    #: this boot's number (None until it has said).
    identity: EndEffectorIdentity | None = None

    def receive(
        self,
        frame: can.Message,
        codec: Codec,
        tick: int,
        trace: Callable[[can.Message], None] | None = None,
    ) -> str:
        """One frame off the bus at ``tick``; returns a reason to stop ("" if none). An error
        frame (bus-off, error passive, any class) is counted and is a reason, named; a frame
        the loop does not act on (its own, looped back by udp_multicast) is dropped before it
        is decoded (and traced); an invalid one is counted by the codec and not used."""
        if frame.is_error_frame:
            codec.receive(frame)  # counted
            return f"bus error frame ({can_errors.describe(frame)})"
        name = codec.name_of(frame.arbitration_id)
        if name and name not in CONSUMED:
            return ""
        if trace is not None:
            trace(frame)
        decoded = codec.receive(frame)
        return self.update(*decoded, tick) if decoded is not None else ""

    def update(self, name: str, signals: dict[str, Any], tick: int) -> str:
        """One decoded, valid frame at ``tick``; returns a reason to stop ("" if none)."""
        if name == "DriveStatus":
            self.drive_seen_tick = tick
            self.drive_count += 1
            self.force_n = float(signals["ForceN"])
            self.drive_state = _DRIVE_STATES[signals["State"]]  # the DBC lists it: checked
            self.drive_faults = int(signals["Faults"])
        elif name == "StageStatus":
            self.stage_count += 1
            self.depth_mm = float(signals["DepthMm"])
        elif name == "EmergencyStop" and int(signals["Source"]) != SOURCE_HILCTL:
            return "emergency stop from the end effector"
        elif name == "EndEffectorIdentity":
            said = EndEffectorIdentity.of(signals)
            rebooted = said.rebooted_since(self.identity)
            self.identity = said
            if rebooted:
                return f"the end effector rebooted (boot {said.boot_id})"
        return ""

    def drive_fault(self) -> str:
        """The drive's latched faults while it reports FAULT ("" otherwise)."""
        if self.drive_state != DriveState.FAULT:
            return ""
        return f"{DriveFault(self.drive_faults)!r}"
