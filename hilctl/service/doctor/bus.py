"""The doctor's CAN checks: the interface as the OS sees it (SocketCAN only: exists, up,
the config's bitrate, error-active, its error counters), then what is heard on it for
:data:`LISTEN_S`: frames of the DBC, the end effector's heartbeat at the DBC's period, its
identity against hilctl's DBC, and its latched faults."""

from __future__ import annotations

import contextlib
import json
import statistics
import subprocess
import time
from dataclasses import dataclass, field

import can

from hilctl.config import HilctlConfig
from hilctl.errors import DeviceLostError
from hilctl.io.bus import make_bus
from hilctl.io.can_errors import describe
from hilctl.io.identity import EndEffectorIdentity
from hilctl.io.protocol import Codec, DriveFault
from hilctl.service.doctor.checks import Check

#: How long the doctor listens to the bus (s), and asks again who the end effector is.
LISTEN_S, ASK_AGAIN_S = 1.5, 0.5
#: The end effector's heartbeat period may be off the DBC's by this share.
PERIOD_TOLERANCE = 0.2


@dataclass
class Heard:
    """What the bus checks found, and the stage's depth for the demodulator's."""

    checks: list[Check] = field(default_factory=list)
    depth_mm: float = 0.0


def bus_checks(cfg: HilctlConfig) -> Heard:
    heard = Heard()
    if cfg.can.interface == "socketcan":
        heard.checks += interface_checks(cfg.can.channel or "vcan0", cfg.can.bitrate)
    else:
        heard.checks.append(
            Check(
                "CAN interface",
                True,
                f"{cfg.can.interface}: not SocketCAN, so the "
                "interface, bitrate, state and error counters are not checked",
                required=False,
            )
        )
    try:
        bus = make_bus(cfg.can)
    except DeviceLostError as err:
        heard.checks.append(Check("CAN bus", False, str(err), "check [can] and the cable"))
        return heard
    try:
        listened = _listen(bus, Codec.load())
    finally:
        bus.shutdown()
    heard.checks += listened.checks()
    heard.depth_mm = listened.depth_mm
    return heard


def interface_checks(channel: str, bitrate: int) -> list[Check]:
    """The SocketCAN interface from ``ip -details -statistics -json link show``."""
    out = subprocess.run(
        ["ip", "-details", "-statistics", "-json", "link", "show", channel],
        capture_output=True,
        text=True,
        timeout=5,
        check=False,
    )
    if out.returncode != 0:
        why = out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "not found"
        bring_up = f"ip link set {channel} up type can bitrate {bitrate}"
        return [Check("CAN interface", False, f"{channel}: {why}", f"bring it up: {bring_up}")]
    (link,) = json.loads(out.stdout)
    checks = []
    up = "UP" in link.get("flags", [])
    checks.append(
        Check(
            "CAN interface",
            up,
            f"{channel} is {'up' if up else 'down'}",
            f"ip link set {channel} up",
        )
    )
    info = (link.get("linkinfo") or {}).get("info_data") or {}
    said = (info.get("bittiming") or {}).get("bitrate")
    if said is None:
        kind = (link.get("linkinfo") or {}).get("info_kind", "?")
        checks.append(Check("CAN bitrate", True, f"{kind}: the OS gives none", required=False))
    else:
        fix = f"ip link set {channel} type can bitrate {bitrate}"
        said_text = f"{said} bit/s, [can] bitrate {bitrate}"
        checks.append(Check("CAN bitrate", said == bitrate, said_text, fix))
    if state := info.get("state"):
        berr = info.get("berr_counter") or {}
        counters = f"tx errors {berr.get('tx', 0)}, rx errors {berr.get('rx', 0)}"
        checks.append(
            Check(
                "CAN state",
                state == "ERROR-ACTIVE",
                f"{state}; {counters}",
                "check the termination and the other nodes' bitrate, then "
                f"ip link set {channel} down && ip link set {channel} up",
            )
        )
    return checks


@dataclass
class _Listened:
    codec: Codec
    heartbeat_ms: float  # the DBC's period of HeartbeatFwsim
    frames: dict[str, int] = field(default_factory=dict)
    heartbeats: list[float] = field(default_factory=list)  # when each was heard
    identity: EndEffectorIdentity | None = None
    faults: int | None = None  # the last DriveStatus's
    depth_mm: float = 0.0
    errors: list[str] = field(default_factory=list)  # error frames, described

    def take(self, frame: can.Message, now: float) -> None:
        if frame.is_error_frame:
            self.errors.append(describe(frame))
            return
        decoded = self.codec.receive(frame)
        if decoded is None:
            return
        name, signals = decoded
        if name == "IdentityRequest":
            return  # the doctor's own, looped back
        self.frames[name] = self.frames.get(name, 0) + 1
        if name == "HeartbeatFwsim":
            self.heartbeats.append(now)
        elif name == "DriveStatus":
            self.faults = int(signals["Faults"])
        elif name == "StageStatus":
            self.depth_mm = float(signals["DepthMm"])
        elif name == "EndEffectorIdentity":
            self.identity = EndEffectorIdentity.of(signals)

    def checks(self) -> list[Check]:
        c = self.codec.counters
        bad = c.short + c.bad_crc + c.out_of_range + c.repeated + c.stale + c.unknown_value
        heard = ", ".join(f"{n} {k}" for n, k in sorted(self.frames.items()))
        out = [
            Check(
                "CAN frames",
                bool(self.frames),
                f"in {LISTEN_S:g} s: {heard or 'none of the DBC'}; {bad} bad, "
                f"{c.unknown_id} of unknown ids, {len(self.errors)} error frames",
                "is the end effector powered, on this bus, at this bitrate? ([can])",
            ),
        ]
        if self.errors:
            out.append(
                Check(
                    "CAN errors",
                    False,
                    ", ".join(sorted(set(self.errors))),
                    "check the cabling and termination",
                )
            )
        out.append(self._heartbeat())
        out.append(self._identity())
        out.append(self._faults())
        return out

    def _heartbeat(self) -> Check:
        name = "end effector heartbeat"
        if len(self.heartbeats) < 2:
            return Check(
                name,
                False,
                f"{len(self.heartbeats)} HeartbeatFwsim in {LISTEN_S:g} s "
                f"(the DBC's period: {self.heartbeat_ms:g} ms)",
                "is the end effector running its firmware?",
            )
        gaps = [b - a for a, b in zip(self.heartbeats, self.heartbeats[1:], strict=False)]
        period_ms = statistics.median(gaps) * 1e3
        ok = abs(period_ms - self.heartbeat_ms) <= PERIOD_TOLERANCE * self.heartbeat_ms
        return Check(
            name,
            ok,
            f"every {period_ms:.0f} ms (the DBC's: {self.heartbeat_ms:g} ms)",
            "the end effector's firmware runs at another period: flash the one built "
            "with hilctl's DBC",
        )

    def _identity(self) -> Check:
        name = "end effector identity"
        if self.identity is None:
            return Check(
                name,
                False,
                "no EndEffectorIdentity (asked twice)",
                "firmware without it, or another protocol: flash the one built with hilctl's DBC",
            )
        said = self.identity.as_dict()
        mismatch = self.identity.mismatch()
        detail = mismatch or (
            f"protocol {said['protocol_version']} (DBC CRC-32 {said['dbc_crc32']}), as hilctl's; "
            f"boot {said['boot_id']}"
        )
        return Check(
            name,
            not mismatch,
            detail,
            "flash the end effector with hilctl's DBC, or install the hilctl that matches it",
        )

    def _faults(self) -> Check:
        name = "end effector faults"
        if self.faults is None:
            return Check(name, False, "no DriveStatus heard", "is the drive powered?")
        latched = [f.name or str(int(f)) for f in DriveFault if self.faults & f]
        return Check(
            name,
            not latched,
            ", ".join(latched) + " latched" if latched else "none latched",
            "check the rig, then hilctl fault-reset (the daemon sends it)",
        )


def _listen(bus: can.BusABC, codec: Codec) -> _Listened:
    heard = _Listened(codec, float(codec.message("HeartbeatFwsim").cycle_time or 100))
    start = asked = time.monotonic()
    _ask(bus, codec)
    while (now := time.monotonic()) - start < LISTEN_S:
        if heard.identity is None and now - asked >= ASK_AGAIN_S:
            _ask(bus, codec)
            asked = now
        try:
            frame = bus.recv(0.05)
        except (can.CanError, OSError) as err:
            heard.errors.append(f"receive failed: {err}")
            break
        if frame is not None:
            heard.take(frame, time.monotonic())
    return heard


def _ask(bus: can.BusABC, codec: Codec) -> None:
    # A bus that takes no frame shows in the checks: nothing heard.
    with contextlib.suppress(can.CanError, OSError):
        bus.send(codec.encode("IdentityRequest", {}))
