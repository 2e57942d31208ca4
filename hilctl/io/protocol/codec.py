"""The codec: encode the DBC's messages with E2E protection, and receive frames under
supervision.

Receiving is :meth:`Codec.receive`: an unknown ID, a short payload, a wrong CRC, a value out
of the DBC's range, a value its value table does not list (a drive state this code does not
know), a repeated counter or a counter that jumps too far (save in the end effector's
identity: :data:`UNSUPERVISED_COUNTER`) is *counted* (by kind, in ``counters``) and returns
None: such a frame never reaches a control input, and every frame
that passes is one the code can use. The first bad frame of a burst is reported through
``on_fault`` once; the burst ends at the next good frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from cantools.database.can import Database, Message

from hilctl.dbc import load_database
from hilctl.io.protocol.e2e import MAX_COUNTER_DELTA
from hilctl.io.protocol.frames import MessageSpec, compile_frame, message_spec

#: Messages whose alive counter is not supervised (their CRC is): the end effector's
#: identity is sent at its boot, when every counter starts again, and is the frame that says
#: it rebooted; supervised, the one frame that tells of a reboot would be refused as stale.
UNSUPERVISED_COUNTER = frozenset({"EndEffectorIdentity"})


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
    unknown_value: int = 0  # a value the DBC's value table does not list
    lost: int = 0  # frames missed between two accepted ones (counter gaps)
    error_frames: int = 0

    def rejected(self) -> int:
        return (
            self.unknown_id
            + self.short
            + self.bad_crc
            + self.out_of_range
            + self.unknown_value
            + self.repeated
            + self.stale
        )


@dataclass
class Codec:
    """Encode/decode the DBC's messages with E2E protection and counter supervision."""

    db: Database
    on_fault: Callable[[str, str], None] | None = None
    #: True: out-of-range values raise (hilctl's commands). False: values are clipped to the
    #: DBC's range first (firmware_sim's status frames, which report physics).
    strict: bool = True
    counters: RxCounters = field(default_factory=RxCounters)
    #: Each message's spec, by name (what the tests hold against cantools).
    specs: dict[str, MessageSpec] = field(default_factory=dict)
    _rx_counter: dict[str, int] = field(default_factory=dict)
    _in_burst: bool = False
    _encoders: dict[str, Callable[[dict[str, Any]], can.Message]] = field(default_factory=dict)
    #: By frame ID: (name, length, the compiled decoder).
    _rx_by_id: dict[int, tuple[str, int, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for msg in self.db.messages:
            spec = message_spec(msg)
            frame = compile_frame(spec, self.strict)
            self.specs[msg.name] = spec
            self._encoders[msg.name] = frame.encode
            self._rx_by_id[msg.frame_id] = (msg.name, msg.length, frame.decode)

    @classmethod
    def load(
        cls,
        path: str | Path | None = None,
        on_fault: Callable[[str, str], None] | None = None,
        strict: bool = True,
    ) -> Codec:
        """The codec of the DBC at ``path``, or of the one shipped in the package (None)."""
        return cls(load_database(path), on_fault, strict=strict)

    def message(self, name: str) -> Message:
        return self.db.get_message_by_name(name)

    def expected_counter(self, name: str) -> int:
        """The alive counter that the next ``name`` frame received should carry (any, before
        the first): what a peer, or a test, puts in a frame this codec takes as in order."""
        return (self._rx_counter.get(name, -1) + 1) & 0xF

    def spec_of(self, frame_id: int) -> MessageSpec | None:
        """The spec of the message with this frame ID (None: the DBC has none)."""
        rx = self._rx_by_id.get(frame_id)
        return self.specs[rx[0]] if rx is not None else None

    def name_of(self, frame_id: int) -> str:
        """The DBC name of a frame ID; "" when the DBC has none."""
        rx = self._rx_by_id.get(frame_id)
        return rx[0] if rx is not None else ""

    def encode(self, name: str, signals: dict[str, Any]) -> can.Message:
        """A protected frame; the counter advances per message.

        ``strict``: the signals must be exactly the message's (Crc and Counter aside, the
        optional ones may be left out) and within the DBC's ranges, else
        ``cantools.database.EncodeError`` (a programming error: callers clip to the DBC's
        ranges); not ``strict``: values are clipped to the ranges. This is the check
        cantools' ``strict=True`` makes, with the ranges bound once.
        """
        return self._encoders[name](signals)

    def receive(self, frame: can.Message) -> tuple[str, dict[str, Any]] | None:
        """(message name, signals) for a good frame; None (and counted) otherwise."""
        if frame.is_error_frame:
            self.counters.error_frames += 1
            self._fault("error_frame", f"CAN error frame 0x{frame.arbitration_id:x}")
            return None
        rx = self._rx_by_id.get(frame.arbitration_id)
        if rx is None:
            self.counters.unknown_id += 1
            self._fault("unknown_id", f"unknown CAN ID 0x{frame.arbitration_id:x}")
            return None
        name, length, decode = rx
        data = frame.data
        if len(data) != length:
            if len(data) < length:
                self.counters.short += 1
                self._fault("short", f"{name}: {len(data)} bytes, {length} expected")
                return None
            data = data[:length]
        signals = decode(int.from_bytes(data, "little"))
        if type(signals) is tuple:  # refused: (kind, what)
            kind, text = signals
            self._count(kind)
            self._fault(kind, text)
            return None
        counter = signals["Counter"]
        last = self._rx_counter.get(name)
        self._rx_counter[name] = counter
        if last is not None and name not in UNSUPERVISED_COUNTER:
            delta = (counter - last) & 0xF
            if delta == 0 or delta > MAX_COUNTER_DELTA:
                kind = "repeated" if delta == 0 else "stale"
                self._count(kind)
                self._fault(
                    kind,
                    f"{name}: counter {counter} repeated"
                    if delta == 0
                    else f"{name}: counter jumped {last} → {counter}",
                )
                return None
            self.counters.lost += delta - 1
        self.counters.good += 1
        self._in_burst = False
        return name, signals

    def _count(self, kind: str) -> None:
        setattr(self.counters, kind, getattr(self.counters, kind) + 1)

    def _fault(self, kind: str, text: str) -> None:
        if not self._in_burst and self.on_fault is not None:
            self.on_fault(kind, text)
        self._in_burst = True
