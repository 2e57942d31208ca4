"""The CAN protocol of the DBC (``hilctl/data/hilctl.dbc``, shipped in the package and read
through :mod:`importlib.resources`; ``config/can/hilctl.dbc`` links to it), read by cantools.

cantools parses the DBC and is the reference for every frame. Each message's signals become a
precompiled layout (start bit, length, sign, cantools' own conversion and rounding), so that
the 1 kHz loop packs and unpacks a frame as one integer, ~4× faster than cantools'
per-call bit packing; tests/test_can_layout.py holds the two equal on every message, over the
whole range of every signal and on arbitrary payloads.

Every frame carries AUTOSAR E2E Profile 2 protection: byte 0 is the CRC-8/AUTOSAR (poly
0x2F, init 0xFF, xorout 0xFF) over bytes 1..7 and the message's data ID, byte 1's low nibble
the alive counter. cantools' ``compute_profile2_crc`` defines it; the table here computes the
same value ~8× faster (a test checks them against each other), which the 1 kHz loop needs.

Receiving is :meth:`Codec.receive`: an unknown ID, a short payload, a wrong CRC, a value out
of the DBC's range, a repeated counter or a counter that jumps too far is *counted* (by
kind, in ``counters``) and returns None: such a frame never reaches a control input. So is
a value that the DBC's value table for its signal does not list (a drive state this code
does not know): every frame that passes is one the code can use. The
first bad frame of a burst is reported through ``on_fault`` once; the burst ends at the next
good frame.
"""

from __future__ import annotations

import enum
import functools
import importlib.resources
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import can
import cantools
from cantools.database.can import Database, Message

from hilctl.errors import ConfigError

#: The DBC inside the installed package (a wheel has no config/ directory).
DBC_RESOURCE = ("hilctl", "data/hilctl.dbc")

#: E2E data ID per message (one byte, distinct so that a frame under the wrong ID fails).
DATA_IDS: dict[str, int] = {
    "EmergencyStop": 0x11, "Sync": 0x22, "DriveCommand": 0x33, "DriveStatus": 0x44,
    "StageCommand": 0x55, "StageStatus": 0x66, "HeartbeatHilctl": 0x77, "HeartbeatFwsim": 0x88,
}  # fmt: skip
#: Bookkeeping signals a caller may leave out, with the value they then get.
OPTIONAL_SIGNALS: dict[str, int] = {"FrameTick": 0, "Reset": 0, "FaultReset": 0}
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
    COMM_TIMEOUT = 1  # no valid DriveCommand for the command timeout (CiA 402 abort)
    TRAVEL_LIMIT = 2
    OVER_FORCE = 4
    ESTOP = 8
    INVALID_COMMAND = 16
    HEARTBEAT_LOST = 32  # hilctl's heartbeat silent for the heartbeat timeout (CiA 301)


class HeartbeatState(enum.IntEnum):
    """HeartbeatHilctl.State: what the controller is doing (STOPPED: a clean exit)."""

    STARTING = 0
    IDLE = 1
    RUNNING = 2
    STOPPED = 3


def dbc_text() -> str:
    """The DBC shipped inside the package."""
    package, name = DBC_RESOURCE
    return importlib.resources.files(package).joinpath(name).read_text(encoding="utf-8")


@functools.cache
def _shipped_database() -> Database:
    db = cantools.database.load_string(dbc_text(), database_format="dbc")
    assert isinstance(db, Database)
    return db


def signal_limits(message: str, signal: str) -> tuple[float, float]:
    """The (minimum, maximum) the shipped DBC gives a signal: what config values that end up
    in that signal are checked against."""
    sig = _shipped_database().get_message_by_name(message).get_signal_by_name(signal)
    lo = -math.inf if sig.minimum is None else float(sig.minimum)
    hi = math.inf if sig.maximum is None else float(sig.maximum)
    return lo, hi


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


@dataclass(frozen=True)
class _Entry:
    """One DBC message, with what encode/receive need per frame looked up once."""

    message: Message
    data_id: int
    names: frozenset[str]  # the signals a caller gives (all but Crc and Counter)
    #: (signal, minimum, maximum, tolerance): cantools' own range rule, a scale's 1e-6.
    ranges: tuple[tuple[str, float, float, float], ...]
    caller_ranges: tuple[tuple[str, float, float, float], ...]  # without Crc and Counter
    #: The signals whose raw field can hold a value outside the DBC's range: the only ones
    #: a decoded frame has to be checked for.
    rx_ranges: tuple[tuple[str, float, float, float], ...]
    optional: tuple[str, ...]  # of OPTIONAL_SIGNALS, those this message has
    #: (signal, the values its DBC value table lists): anything else is refused on receipt.
    choices: tuple[tuple[str, frozenset[int]], ...]
    layout: tuple[_Field, ...]  # the bit layout, from the DBC
    packer: Packer  # the layout compiled (:func:`compile_layout`)
    #: Crc (0 while packing: the CRC is computed over the packed bytes), Counter (replaced)
    #: and the optional signals' values, under what a caller gives.
    defaults: dict[str, int]
    all_names: frozenset[str]  # names, Crc and Counter
    length: int
    frame_id: int


def _entry(msg: Message) -> _Entry:
    ranges = tuple(
        (
            sig.name,
            -math.inf if sig.minimum is None else float(sig.minimum),
            math.inf if sig.maximum is None else float(sig.maximum),
            abs(sig.conversion.scale) * 1e-6,
        )
        for sig in msg.signals
    )
    names = frozenset(sig.name for sig in msg.signals) - {"Crc", "Counter"}
    own = tuple(r for r in ranges if r[0] in names)
    rx = tuple(
        r
        for r, sig in zip(ranges, msg.signals, strict=True)
        if not (r[1] <= min(_field_span(sig)) and max(_field_span(sig)) <= r[2])
    )
    optional = tuple(n for n in OPTIONAL_SIGNALS if n in names)
    choices = tuple(
        (sig.name, frozenset(int(v) for v in sig.choices)) for sig in msg.signals if sig.choices
    )
    layout = _layout(msg)
    return _Entry(
        msg, DATA_IDS[msg.name], names, ranges, own, rx, optional, choices, layout,
        compile_layout(layout),
        {"Crc": 0, "Counter": 0, **{n: OPTIONAL_SIGNALS[n] for n in optional}},
        names | {"Crc", "Counter"},
        msg.length,
        msg.frame_id,
    )  # fmt: skip


def _field_span(sig: Any) -> tuple[float, float]:
    """The physical values at the raw field's two extremes."""
    bits = sig.length
    lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if sig.is_signed else (0, 2**bits - 1)
    scale, offset = float(sig.conversion.scale), float(sig.conversion.offset)
    return lo * scale + offset, hi * scale + offset


#: How a field's physical value becomes its raw integer (cantools' own rules, inlined).
_IDENTITY, _LINEAR, _CANTOOLS = 0, 1, 2


class _Field(NamedTuple):
    """One signal's place in the 64-bit little-endian payload word, from the DBC."""

    name: str
    start: int
    mask: int  # (1 << length) - 1
    sign_bit: int  # 1 << (length - 1) if signed, else 0
    raw_min: int  # what the field holds
    raw_max: int
    scale: Any  # int or float, as cantools' conversion has it (its decode keeps the type)
    offset: Any
    rule: int  # _IDENTITY: round(v); _LINEAR: round((v − offset) / scale); else to_raw(v)
    to_raw: Callable[[float], int | float]  # cantools' conversion


def _layout(msg: Message) -> tuple[_Field, ...]:
    """The message's precompiled layout: struct offsets from the DBC, so that a frame is one
    integer of shifts and masks instead of cantools' per-call bit packing. Only
    little-endian integer signals (all of this DBC's); anything else is refused when the
    codec is built. Tested equal to cantools' encode and decode (tests/test_can_layout.py).

    The rounding is cantools': ``LinearConversion.numeric_scaled_to_raw`` is
    ``round((v − offset) / scale)``, and ``IdentityConversion``'s (an integer signal) and
    ``LinearIntegerConversion``'s with scale 1 and offset 0 are ``round(v)``; any other
    conversion calls cantools."""
    out = []
    for sig in msg.signals:
        conv = sig.conversion
        if sig.byte_order != "little_endian" or conv.is_float or sig.multiplexer_ids:
            raise ConfigError(f"{msg.name}.{sig.name}: only little-endian integer signals")
        kind = type(conv).__name__
        if kind == "IdentityConversion" or (
            kind == "LinearIntegerConversion" and (conv.scale, conv.offset) == (1, 0)
        ):
            rule = _IDENTITY
        elif type(conv).__name__ == "LinearConversion":
            rule = _LINEAR
        else:
            rule = _CANTOOLS
        mask = (1 << sig.length) - 1
        sign = 1 << (sig.length - 1) if sig.is_signed else 0
        lo, hi = (-sign, sign - 1) if sign else (0, mask)
        out.append(
            _Field(sig.name, sig.start, mask, sign, lo, hi, conv.scale, conv.offset, rule,
                   conv.numeric_scaled_to_raw)
        )  # fmt: skip
    return tuple(out)


class Packer(NamedTuple):
    """A message's layout compiled to two functions: ``pack(values) → payload word`` and
    ``unpack(word) → values``."""

    pack: Callable[[dict[str, Any]], int]
    unpack: Callable[[int], dict[str, Any]]


def compile_layout(layout: tuple[_Field, ...]) -> Packer:
    """The layout as straight-line code, one statement per signal and no loop, as
    :mod:`dataclasses` writes its ``__init__``. ``pack`` is cantools' ``Message.encode``
    with ``strict=False`` (a value whose raw field cannot hold it is an EncodeError);
    ``unpack`` is ``Message.decode`` with ``decode_choices=False``, the same values of the same
    types. The constants (scales, offsets, cantools' conversions) are bound as they are, never
    printed, so that no float is rounded on the way."""
    env: dict[str, Any] = {"EncodeError": cantools.database.EncodeError, "round": round}
    pack = ["def pack(v):", "    w = 0"]
    unpack = ["def unpack(w):"]
    for k, f in enumerate(layout):
        env[f"S{k}"], env[f"O{k}"], env[f"T{k}"] = f.scale, f.offset, f.to_raw
        pack += [f"    x = v[{f.name!r}]", *_store_lines(f, k, check=True)]
        unpack += _load_lines(f, k)
    pack.append("    return w")
    unpack.append(
        "    return {" + ", ".join(f"{f.name!r}: v{k}" for k, f in enumerate(layout)) + "}"
    )
    exec("\n".join(pack) + "\n\n" + "\n".join(unpack), env)
    return Packer(env["pack"], env["unpack"])


def _store_lines(f: _Field, k: int, check: bool) -> list[str]:
    """Statements that put field ``k``'s value ``x`` into the payload word ``w`` (its
    constants S, O, T bound as ``S{k}``…): cantools' rounding, and (``check``) an
    EncodeError for a raw value the field cannot hold."""
    raw = {
        _IDENTITY: "round(x)",
        _LINEAR: f"round((x - O{k}) / S{k})",
        _CANTOOLS: f"int(T{k}(x))",
    }[f.rule]
    lines = [f"    r = {raw}"]
    if check:
        lines += [
            f"    if not {f.raw_min} <= r <= {f.raw_max}:",
            f"        raise EncodeError(f'{f.name} = {{x}} does not fit its field')",
        ]
    return [*lines, f"    w |= (r & {f.mask}) << {f.start}"]


def _load_lines(f: _Field, k: int) -> list[str]:
    """Statements that leave field ``k``'s value in ``v{k}``, from the payload word ``w``:
    the raw integer, its sign, then cantools' scaling (an identity field's value is its raw
    integer, as cantools' ``raw_to_scaled`` returns it)."""
    lines = [f"    r{k} = (w >> {f.start}) & {f.mask}"]
    if f.sign_bit:
        lines += [f"    if r{k} & {f.sign_bit}:", f"        r{k} -= {f.mask + 1}"]
    return [*lines, f"    v{k} = r{k}" if f.rule == _IDENTITY else f"    v{k} = r{k} * S{k} + O{k}"]


def _crc_lines(length: int, data_id: int) -> list[str]:
    """Statements that leave in ``c`` the E2E Profile 2 CRC of the payload word ``w``
    (:func:`profile2_crc`). An 8-byte payload takes four look-ups in :func:`_crc_word_tables`
    (bytes 1–2, 3–4, 5–6 and 7, the data ID folded into a constant); a shorter one the
    byte-by-byte table, unrolled."""
    if length == 8:
        return [
            f"    c = {_crc_constant(data_id)} ^ CRC12[(w >> 8) & 0xFFFF] ^ "
            "CRC34[(w >> 24) & 0xFFFF] ^ CRC56[(w >> 40) & 0xFFFF] ^ CRC7[w >> 56]"
        ]
    lines = ["    c = 0xFF"]
    lines += [f"    c = CRC[c ^ ((w >> {8 * i}) & 0xFF)]" for i in range(1, length)]
    return [*lines, f"    c = CRC[c ^ {data_id}] ^ 0xFF"]


def _crc_power(x: int, times: int) -> int:
    """The CRC table applied ``times`` times: a GF(2)-linear map of one byte."""
    for _ in range(times):
        x = _TABLE[x]
    return x


def _crc_constant(data_id: int) -> int:
    """The part of an 8-byte payload's CRC that does not depend on bytes 1–7: the init
    value 0xFF through all eight table steps, the data ID through the last, the xorout."""
    return _crc_power(0xFF, 8) ^ _crc_power(data_id, 1) ^ 0xFF


@functools.cache
def _crc_word_tables() -> dict[str, list[int]]:
    """Each payload byte's share of the CRC (the table is linear: byte k of 1–7 goes
    through 9 − k steps), paired into 16-bit tables so that a frame takes four look-ups."""
    share = {k: [_crc_power(b, 9 - k) for b in range(256)] for k in range(1, 8)}

    def pair(lo: int, hi: int) -> list[int]:
        a, b = share[lo], share[hi]
        return [a[x & 0xFF] ^ b[x >> 8] for x in range(1 << 16)]

    return {"CRC12": pair(1, 2), "CRC34": pair(3, 4), "CRC56": pair(5, 6), "CRC7": share[7]}


def _range_fits_field(f: _Field, lo: float, hi: float, tol: float) -> bool:
    """Whether every value that passes the range rule (within ``tol`` of [lo, hi], or
    clipped to it) becomes a raw integer its field holds, so that encode need not check it:
    rounding and correctly rounded arithmetic are monotonic, so the two ends decide."""
    if f.rule == _CANTOOLS or not (math.isfinite(lo) and math.isfinite(hi)):
        return False
    if f.rule == _IDENTITY:
        ends = [round(lo - tol), round(hi + tol)]
    else:
        ends = [round((lo - tol - f.offset) / f.scale), round((hi + tol - f.offset) / f.scale)]
    return f.raw_min <= min(ends) and max(ends) <= f.raw_max


class FrameCodec(NamedTuple):
    """One message's whole frame path compiled (:func:`compile_frame`)."""

    #: signals → can.Message (counter advanced, CRC in byte 0), or EncodeError/ValueError.
    encode: Callable[[dict[str, Any]], can.Message]
    #: payload word → the signals (a dict), or (kind, text) for a frame to refuse.
    decode: Callable[[int], dict[str, Any] | tuple[str, str]]


def frame_class(frame_id: int, length: int, name: str) -> type[can.Message]:
    """The can.Message subclass of one DBC message's frames, as the codec makes them: every
    field but the payload is the same for each, so it is a class attribute (a frame's own
    value, once set, is the instance's), and making a frame sets one attribute instead of
    the twelve of ``can.Message.__init__`` (0.16 against 0.48 µs, four frames a lockstep
    tick). A plain can.Message to everything that reads it: python-can, cantools, the
    tests."""

    def init(self: can.Message, data: bytearray) -> None:
        self.data = data

    fields = {
        "timestamp": 0.0, "arbitration_id": frame_id, "is_extended_id": False,
        "is_remote_frame": False, "is_error_frame": False, "channel": None, "dlc": length,
        "is_fd": False, "is_rx": True, "bitrate_switch": False, "error_state_indicator": False,
    }  # fmt: skip
    return type(name, (can.Message,), {"__init__": init, **fields})


def compile_frame(entry: _Entry, strict: bool) -> FrameCodec:
    """:meth:`Codec.encode` and the per-message part of :meth:`Codec.receive` for one
    message as straight-line code: the defaults, the range rule, the layout, the alive
    counter and the CRC of one frame in one function, with the constants bound once. The
    same bytes and values as the general path (:meth:`Packer.pack`, :func:`profile2_crc`),
    which the tests hold equal to cantools."""
    env: dict[str, Any] = {
        "EncodeError": cantools.database.EncodeError, "round": round, "min": min, "max": max,
        "Frame": frame_class(entry.frame_id, entry.length, entry.message.name),
        "bytearray": bytearray, "CRC": _TABLE, **_crc_word_tables(),
        "COUNTER": [-1],
        "REQUIRED": entry.names - set(entry.optional), "ALL": entry.all_names,
        "EXPECTED": sorted(entry.names), "sorted": sorted,
    }  # fmt: skip
    ranges = {sig: (lo, hi, tol) for sig, lo, hi, tol in entry.caller_ranges}
    enc = ["def encode(s):"]
    if strict:  # exactly the message's signals (the optional ones may be left out)
        enc += [
            "    if not ALL.issuperset(s) or not REQUIRED.issubset(s):",
            f"        raise EncodeError(f'{entry.message.name}: signals {{sorted(s)}}, "
            "expected {EXPECTED}')",
        ]
    enc += ["    n = (COUNTER[0] + 1) & 0xF", "    COUNTER[0] = n", "    w = 0"]
    dec = ["def decode(w):"]
    dec += _crc_lines(entry.length, entry.data_id)
    dec += ["    if c != w & 0xFF:", "        return BAD_CRC"]
    env["BAD_CRC"] = ("bad_crc", f"{entry.message.name}: CRC mismatch")
    rx = {sig: (lo, hi) for sig, lo, hi, _ in entry.rx_ranges}
    out = []
    for k, f in enumerate(entry.layout):
        env[f"S{k}"], env[f"O{k}"], env[f"T{k}"] = f.scale, f.offset, f.to_raw
        # ---- encode
        if f.name == "Counter":
            enc.append(f"    w |= (n & {f.mask}) << {f.start}")
        elif f.name != "Crc":  # the Crc field is 0 while packing: byte 0 gets the CRC
            if f.name in OPTIONAL_SIGNALS:
                env[f"D{k}"] = OPTIONAL_SIGNALS[f.name]
                enc.append(f"    x = s.get({f.name!r}, D{k})")
            else:
                enc.append(f"    x = s[{f.name!r}]")
            if f.name in ranges:
                env[f"L{k}"], env[f"H{k}"] = ranges[f.name][0], ranges[f.name][1]
                env[f"LT{k}"] = ranges[f.name][0] - ranges[f.name][2]
                env[f"HT{k}"] = ranges[f.name][1] + ranges[f.name][2]
                enc.append(f"    if not LT{k} <= x <= HT{k}:")
                if strict:
                    enc.append(
                        f'        raise EncodeError(f\'Expected signal "{f.name}" value in '
                        f'[{{L{k}}}, {{H{k}}}] in message "{entry.message.name}", '
                        "but got {x}.')"
                    )
                else:  # NaN fails the test above and stays NaN (round() then refuses it)
                    enc.append(f"        x = min(max(x, L{k}), H{k})")
            fits = f.name in ranges and _range_fits_field(f, *ranges[f.name])
            enc += _store_lines(f, k, check=not fits)
        # ---- decode
        dec += _load_lines(f, k)
        if f.name in rx:
            env[f"RL{k}"], env[f"RH{k}"] = rx[f.name]
            dec += [
                f"    if not RL{k} <= v{k} <= RH{k}:",
                f"        return ('out_of_range', f'{entry.message.name}.{f.name} = "
                f"{{v{k}}} out of range')",
            ]
        out.append(f"{f.name!r}: v{k}")
    for sig, known in entry.choices:
        k = next(i for i, f in enumerate(entry.layout) if f.name == sig)
        env[f"C{k}"] = known
        dec += [
            f"    if v{k} not in C{k}:",
            f"        return ('unknown_value', f'{entry.message.name}.{sig} = {{v{k}}} is "
            "not in the DBC')",
        ]
    enc += _crc_lines(entry.length, entry.data_id)
    enc.append(f"    return Frame(bytearray(((w & ~0xFF) | c).to_bytes({entry.length}, 'little')))")
    dec.append("    return {" + ", ".join(out) + "}")
    exec("\n".join(enc) + "\n\n" + "\n".join(dec), env)
    return FrameCodec(env["encode"], env["decode"])


@dataclass
class Codec:
    """Encode/decode the DBC's messages with E2E protection and counter supervision."""

    db: Database
    on_fault: Callable[[str, str], None] | None = None
    #: True: out-of-range values raise (hilctl's commands). False: values are clipped to the
    #: DBC's range first (firmware_sim's status frames, which report physics).
    strict: bool = True
    counters: RxCounters = field(default_factory=RxCounters)
    _rx_counter: dict[str, int] = field(default_factory=dict)
    _in_burst: bool = False
    _by_name: dict[str, _Entry] = field(default_factory=dict)
    _by_id: dict[int, _Entry] = field(default_factory=dict)
    #: Per message, its compiled frame (:func:`compile_frame`): the encoder by name, and
    #: (name, length, decoder) by ID.
    _encoders: dict[str, Callable[[dict[str, Any]], can.Message]] = field(default_factory=dict)
    _rx_by_id: dict[int, tuple[str, int, Any]] = field(default_factory=dict)
    _names: dict[int, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for msg in self.db.messages:
            if msg.name not in DATA_IDS:
                raise ConfigError(f"DBC message {msg.name} has no E2E data ID")
            entry = _entry(msg)
            self._by_name[msg.name] = entry
            self._by_id[msg.frame_id] = entry
            frame = compile_frame(entry, self.strict)
            self._encoders[msg.name] = frame.encode
            self._rx_by_id[msg.frame_id] = (msg.name, msg.length, frame.decode)
            self._names[msg.frame_id] = msg.name

    @classmethod
    def load(
        cls,
        path: str | Path | None = None,
        on_fault: Callable[[str, str], None] | None = None,
        strict: bool = True,
    ) -> Codec:
        """The codec of the DBC at ``path``, or of the one shipped in the package (None)."""
        try:
            db = (
                cantools.database.load_file(str(path))
                if path is not None
                else cantools.database.load_string(dbc_text(), database_format="dbc")
            )
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as err:
            raise ConfigError(f"{path or 'the shipped DBC'}: cannot load the DBC: {err}") from None
        assert isinstance(db, Database)
        return cls(db, on_fault, strict=strict)

    def message(self, name: str) -> Message:
        return self.db.get_message_by_name(name)

    def expected_counter(self, name: str) -> int:
        """The alive counter that the next ``name`` frame received should carry (any, before
        the first): what a peer, or a test, puts in a frame this codec takes as in order."""
        return (self._rx_counter.get(name, -1) + 1) & 0xF

    def name_of(self, frame_id: int) -> str:
        """The DBC name of a frame ID; "" when the DBC has none."""
        return self._names.get(frame_id, "")

    def encode(self, name: str, signals: dict[str, Any]) -> can.Message:
        """A protected frame; the counter advances per message.

        ``strict``: the signals must be exactly the message's (Crc and Counter aside, the
        optional ones may be left out) and within the DBC's ranges, else
        ``cantools.database.EncodeError`` (a programming error: callers clip to the DBC's
        ranges); not ``strict``: values are clipped to the ranges. This is the check
        cantools' ``strict=True`` makes, with the ranges bound once; the bytes come from the
        message's compiled frame (:func:`compile_frame`, equal to cantools'
        ``Message.encode``, which stays the reference in the tests).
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
            setattr(self.counters, kind, getattr(self.counters, kind) + 1)
            self._fault(kind, text)
            return None
        counter = signals["Counter"]
        last = self._rx_counter.get(name)
        self._rx_counter[name] = counter
        if last is not None:
            delta = (counter - last) & 0xF
            if delta == 0 or delta > MAX_COUNTER_DELTA:
                kind = "repeated" if delta == 0 else "stale"
                setattr(self.counters, kind, getattr(self.counters, kind) + 1)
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

    def _fault(self, kind: str, text: str) -> None:
        if not self._in_burst and self.on_fault is not None:
            self.on_fault(kind, text)
        self._in_burst = True
