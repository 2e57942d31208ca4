"""The end effector as the daemon sees it between runs: its last DriveStatus and StageStatus,
followed while idle (through the runs' codec, so that the alive counters stay in step), and
whether a realtime run may start on it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from hilctl.io.protocol import DriveFault, DriveState

#: A DriveStatus older than this: the end effector is silent (not ready for a realtime run).
END_EFFECTOR_SILENT_S = 1.0


@dataclass
class EndEffectorView:
    """What the end effector last reported while the daemon was idle."""

    drive_state: int | None = None
    faults: int = 0
    depth_mm: float | None = None
    seen_at: float | None = None  # time.monotonic() of the last DriveStatus

    def update(self, name: str, signals: dict[str, Any], now: float) -> None:
        if name == "DriveStatus":
            self.drive_state = int(signals["State"])
            self.faults = int(signals["Faults"])
            self.seen_at = now
        elif name == "StageStatus":
            self.depth_mm = float(signals["DepthMm"])

    def silent(self, now: float) -> bool:
        return self.seen_at is None or now - self.seen_at > END_EFFECTOR_SILENT_S

    def latched(self) -> list[str]:
        """The names of the latched faults (empty: none)."""
        return [f.name or str(int(f)) for f in DriveFault if self.faults & f]

    def refusal(self, now: float) -> str:
        """Why a realtime run cannot start on this end effector ("" if it can): silent, or
        with latched faults, which only the operator's fault reset clears."""
        if self.silent(now):
            return "not ready: no DriveStatus from the end effector (is it on the bus?)"
        if self.latched():
            return (
                f"the end effector has latched faults ({', '.join(self.latched())}): check the "
                "rig, then hilctl fault-reset"
            )
        return ""

    def as_dict(self, now: float) -> dict[str, Any]:
        return {
            "seen": not self.silent(now),
            "drive_state": DriveState(self.drive_state).name.lower()
            if self.drive_state is not None
            else None,
            "latched_faults": self.latched(),
            "depth_mm": self.depth_mm,
        }
