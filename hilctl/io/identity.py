"""What the end effector says of itself (EndEffectorIdentity, sent at boot and on request):
the protocol it speaks, its DBC's version and CRC-32, and a number drawn at each boot. hilctl
compares the protocol with its own DBC's (:func:`hilctl.dbc.shipped_identity`) and tells a
reboot by a boot frame, or a new boot number, after the first it heard."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from hilctl.dbc import ProtocolIdentity, shipped_identity
from hilctl.io.protocol import IdentityReason


@dataclass(frozen=True)
class EndEffectorIdentity:
    protocol: ProtocolIdentity
    boot_id: int
    at_boot: bool  # sent as it booted (not in answer to a request)

    @classmethod
    def of(cls, signals: dict[str, Any]) -> EndEffectorIdentity:
        protocol = ProtocolIdentity(int(signals["ProtocolVersion"]), int(signals["DbcCrc32"]))
        at_boot = int(signals["Reason"]) == IdentityReason.BOOT
        return cls(protocol, int(signals["BootId"]), at_boot)

    def rebooted_since(self, before: EndEffectorIdentity | None) -> bool:
        """Whether this frame says the end effector has booted since ``before`` (None: the
        first heard, which says nothing of a reboot)."""
        return before is not None and (self.at_boot or self.boot_id != before.boot_id)

    def mismatch(self, ours: ProtocolIdentity | None = None) -> str:
        """Why hilctl must not drive this end effector ("" if their protocols agree)."""
        ours = ours or shipped_identity()
        if self.protocol == ours:
            return ""
        return f"the end effector speaks {self.protocol}, hilctl {ours}: update one of them"

    def as_dict(self) -> dict[str, Any]:
        return {
            "protocol_version": self.protocol.version,
            "dbc_crc32": f"{self.protocol.crc32:08x}",
            "boot_id": self.boot_id,
            "matches": not self.mismatch(),
        }
