"""The CAN protocol of ``config/can/hilctl.dbc``: encode and decode through cantools only.

Every frame carries AUTOSAR E2E Profile 2 protection: byte 0 is the CRC-8/AUTOSAR (poly
0x2F, init 0xFF, xorout 0xFF) over bytes 1..7 and the message's data ID, byte 1's low nibble
the alive counter. cantools' ``compute_profile2_crc`` defines it; the table here computes the
same value ~8× faster (a test checks them against each other), which the 1 kHz loop needs.

Receiving is :meth:`Codec.receive`: an unknown ID, a short payload, a wrong CRC, a value out
of the DBC's range, a repeated counter or a counter that jumps too far is *counted* (by
kind, in ``counters``) and returns None: such a frame never reaches a control input. The
first bad frame of a burst is reported through ``on_fault`` once; the burst ends at the next
good frame.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.database.can import Database, Message

from hilctl.errors import ConfigError

DBC_PATH = Path(__file__).resolve().parents[1] / "config" / "can" / "hilctl.dbc"

#: E2E data ID per message (one byte, distinct so that a frame under the wrong ID fails).
DATA_IDS: dict[str, int] = {
    "EmergencyStop": 0x11, "Sync": 0x22, "DriveCommand": 0x33, "DriveStatus": 0x44,
    "StageCommand": 0x55, "StageStatus": 0x66, "HeartbeatHilctl": 0x77, "HeartbeatFwsim": 0x88,
}  # fmt: skip
#: A counter may advance by at most this much (frames lost in between are tolerated).
MAX_COUNTER_DELTA = 3


class EstopReason(enum.IntEnum):
    OPERATOR = 1
    SUPERVISOR = 2
    DRIVE_FAULT = 3
    COMM_TIMEOUT = 4


class DriveState(enum.IntEnum):
    DISABLED = 0
    ENABLED = 1
    FAULT = 2
    RAMPING = 3


class DriveFault(enum.IntFlag):
    COMM_TIMEOUT = 1
    TRAVEL_LIMIT = 2
    OVER_FORCE = 4
    ESTOP = 8
    INVALID_COMMAND = 16


def _crc8_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return table


_TABLE = _crc8_table()


def profile2_crc(payload: bytes | bytearray, data_id: int) -> int:
    """CRC-8/AUTOSAR over payload[1:8] then the data ID, as cantools' profile 2."""
    crc = 0xFF
    for b in payload[1:8]:
        crc = _TABLE[crc ^ b]
    crc = _TABLE[crc ^ data_id]
    return crc ^ 0xFF


@dataclass
class RxCounters:
    """Rejected frames by kind, and good ones."""

    good: int = 0
    unknown_id: int = 0
    short: int = 0
    bad_crc: int = 0
    out_of_range: int = 0
    repeated: int = 0
    stale: int = 0
    lost: int = 0  # frames missed between two accepted ones (counter gaps)
    error_frames: int = 0

    def rejected(self) -> int:
        return (
            self.unknown_id
            + self.short
            + self.bad_crc
            + self.out_of_range
            + self.repeated
            + self.stale
        )


@dataclass
class Codec:
    """Encode/decode the DBC's messages with E2E protection and counter supervision."""

    db: Database
    on_fault: Callable[[str, str], None] | None = None
    #: True: out-of-range values raise (hilctl's commands). False: values are clipped to the
    #: DBC's range first (firmware_sim's status frames, which report physics), then encoded
    #: without cantools' per-call check, which is the costliest part of an encode.
    strict: bool = True
    counters: RxCounters = field(default_factory=RxCounters)
    _tx_counter: dict[str, int] = field(default_factory=dict)
    _rx_counter: dict[str, int] = field(default_factory=dict)
    _in_burst: bool = False

    @classmethod
    def load(
        cls,
        path: str | Path = DBC_PATH,
        on_fault: Callable[[str, str], None] | None = None,
        strict: bool = True,
    ) -> Codec:
        try:
            db = cantools.database.load_file(str(path))
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as err:
            raise ConfigError(f"{path}: cannot load the DBC: {err}") from None
        assert isinstance(db, Database)
        return cls(db, on_fault, strict=strict)

    def message(self, name: str) -> Message:
        return self.db.get_message_by_name(name)

    def encode(self, name: str, signals: dict[str, Any]) -> can.Message:
        """A protected frame; the counter advances per message. Values are range-checked
        against the DBC (``strict``): out of range raises ``cantools.database.EncodeError``
        (a programming error: callers clip to the DBC's ranges)."""
        msg = self.db.get_message_by_name(name)
        counter = (self._tx_counter.get(name, -1) + 1) & 0xF
        self._tx_counter[name] = counter
        values = {**signals, "Crc": 0, "Counter": counter}
        if not self.strict:
            for sig in msg.signals:
                v = values[sig.name]
                lo = sig.minimum if sig.minimum is not None else v
                hi = sig.maximum if sig.maximum is not None else v
                values[sig.name] = min(max(v, lo), hi)
        data = bytearray(msg.encode(values, strict=self.strict))
        data[0] = profile2_crc(data, DATA_IDS[name])
        return can.Message(arbitration_id=msg.frame_id, data=data, is_extended_id=False)

    def receive(self, frame: can.Message) -> tuple[str, dict[str, Any]] | None:
        """(message name, signals) for a good frame; None (and counted) otherwise."""
        c = self.counters
        if frame.is_error_frame:
            c.error_frames += 1
            self._fault("error_frame", f"CAN error frame 0x{frame.arbitration_id:x}")
            return None
        try:
            msg = self.db.get_message_by_frame_id(frame.arbitration_id)
        except KeyError:
            c.unknown_id += 1
            self._fault("unknown_id", f"unknown CAN ID 0x{frame.arbitration_id:x}")
            return None
        data = bytes(frame.data)
        if len(data) < msg.length:
            c.short += 1
            self._fault("short", f"{msg.name}: {len(data)} bytes, {msg.length} expected")
            return None
        if profile2_crc(data, DATA_IDS[msg.name]) != data[0]:
            c.bad_crc += 1
            self._fault("bad_crc", f"{msg.name}: CRC mismatch")
            return None
        try:
            signals: dict[str, Any] = dict(msg.decode(data, decode_choices=False))  # type: ignore[arg-type]
        except (ValueError, cantools.database.DecodeError) as err:
            c.out_of_range += 1
            self._fault("out_of_range", f"{msg.name}: {err}")
            return None
        for sig in msg.signals:
            v = signals[sig.name]
            if (sig.minimum is not None and v < sig.minimum) or (
                sig.maximum is not None and v > sig.maximum
            ):
                c.out_of_range += 1
                self._fault("out_of_range", f"{msg.name}.{sig.name} = {v} out of range")
                return None
        counter = int(signals["Counter"])
        last = self._rx_counter.get(msg.name)
        self._rx_counter[msg.name] = counter
        if last is not None:
            delta = (counter - last) & 0xF
            if delta == 0:
                c.repeated += 1
                self._fault("repeated", f"{msg.name}: counter {counter} repeated")
                return None
            if delta > MAX_COUNTER_DELTA:
                c.stale += 1
                self._fault("stale", f"{msg.name}: counter jumped {last} → {counter}")
                return None
            c.lost += delta - 1
        c.good += 1
        self._in_burst = False
        return msg.name, signals

    def _fault(self, kind: str, text: str) -> None:
        if not self._in_burst and self.on_fault is not None:
            self.on_fault(kind, text)
        self._in_burst = True
