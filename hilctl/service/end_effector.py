"""The end effector as the daemon sees it between runs: its last DriveStatus and StageStatus,
what it says of itself (EndEffectorIdentity), followed while idle (through the runs' codec, so
that the alive counters stay in step), and whether a realtime run may start on it: not on a
silent one, one with latched faults, one that speaks another protocol or has not said which,
nor one that rebooted since the daemon first heard it (latched here until the operator's
fault reset: a rebooted end effector has lost whatever state the run relied on, and its own
latches with it)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from hilctl.io.identity import EndEffectorIdentity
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
    identity: EndEffectorIdentity | None = None  # what it last said of itself
    rebooted: str = ""  # a reboot seen since the last fault reset: how it showed

    def update(self, name: str, signals: dict[str, Any], now: float) -> None:
        if name == "DriveStatus":
            self.drive_state = int(signals["State"])
            self.faults = int(signals["Faults"])
            self.seen_at = now
        elif name == "StageStatus":
            self.depth_mm = float(signals["DepthMm"])
        elif name == "EndEffectorIdentity":
            self.identify(EndEffectorIdentity.of(signals))

    def identify(self, said: EndEffectorIdentity) -> None:
        """The end effector said who it is (idle, or in a run's last status)."""
        before = self.identity
        if before is not None and said.rebooted_since(before):
            self.rebooted = f"boot {said.boot_id} after boot {before.boot_id}"
        self.identity = said

    def fault_reset(self) -> None:
        """The operator's reset: the reboot latch goes with the end effector's own."""
        self.rebooted = ""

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
        if self.identity is None:
            return (
                "not ready: the end effector has not said who it is (no EndEffectorIdentity: "
                "firmware without it, or another protocol)"
            )
        if mismatch := self.identity.mismatch():
            return mismatch
        if self.rebooted:
            return (
                f"the end effector rebooted ({self.rebooted}): check the rig, then "
                "hilctl fault-reset"
            )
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
            "identity": self.identity.as_dict() if self.identity is not None else None,
            "rebooted": self.rebooted or None,
        }
