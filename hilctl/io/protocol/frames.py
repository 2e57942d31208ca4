"""One DBC message's whole frame path, compiled: what :class:`~.codec.Codec` encodes and
decodes with.

:func:`message_spec` looks up, once, what a frame of the message needs (its ranges, value
tables, optional signals, layout); :func:`compile_frame` turns that into two straight-line
functions, the defaults, the range rule, the layout (:mod:`.layout`), the alive counter and
the CRC (:func:`.e2e.word_crc`) of one frame each, with the constants bound once. The
same bytes and values as cantools' ``Message.encode``/``decode``, which the tests hold them
equal to.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import can
import cantools
from cantools.database.can import Message

from hilctl.errors import ConfigError
from hilctl.io.protocol import e2e
from hilctl.io.protocol.layout import (
    Field,
    Packer,
    compile_layout,
    constants,
    field_span,
    layout,
    load_lines,
    range_fits_field,
    store_lines,
)

#: Bookkeeping signals a caller may leave out, with the value they then get.
OPTIONAL_SIGNALS: dict[str, int] = {"FrameTick": 0, "Reset": 0, "FaultReset": 0}
#: A signal's range: (name, minimum, maximum, tolerance: cantools' rule, a scale's 1e-6).
Range = tuple[str, float, float, float]


@dataclass(frozen=True)
class MessageSpec:
    """One DBC message, with what encode and receive need per frame looked up once."""

    message: Message
    data_id: int
    names: frozenset[str]  # the signals a caller gives (all but Crc and Counter)
    caller_ranges: tuple[Range, ...]  # the ranges of those
    #: The signals whose raw field can hold a value outside the DBC's range: the only ones
    #: a decoded frame has to be checked for.
    rx_ranges: tuple[Range, ...]
    optional: tuple[str, ...]  # of OPTIONAL_SIGNALS, those this message has
    #: (signal, the values its DBC value table lists): anything else is refused on receipt.
    choices: tuple[tuple[str, frozenset[int]], ...]
    fields: tuple[Field, ...]
    packer: Packer  # the layout compiled alone (the tests' handle on it)


def message_spec(msg: Message) -> MessageSpec:
    """The spec of one message; ConfigError for a message this protocol cannot carry."""
    if msg.name not in e2e.DATA_IDS:
        raise ConfigError(f"DBC message {msg.name} has no E2E data ID")
    if msg.length != e2e.PAYLOAD_BYTES:
        raise ConfigError(f"DBC message {msg.name}: {msg.length} bytes, E2E frames have 8")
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
    rx = tuple(
        r
        for r, sig in zip(ranges, msg.signals, strict=True)
        if not (r[1] <= min(field_span(sig)) and max(field_span(sig)) <= r[2])
    )
    choices = tuple(
        (sig.name, frozenset(int(v) for v in sig.choices)) for sig in msg.signals if sig.choices
    )
    fields = layout(msg)
    return MessageSpec(
        msg, e2e.DATA_IDS[msg.name], names, tuple(r for r in ranges if r[0] in names), rx,
        tuple(n for n in OPTIONAL_SIGNALS if n in names), choices, fields,
        compile_layout(fields),
    )  # fmt: skip


def frame_class(frame_id: int, length: int, name: str) -> type[can.Message]:
    """The can.Message subclass of one message's frames, as the codec makes them: every
    field but the payload is the same for each, so it is a class attribute (a frame's own
    value, once set, is the instance's), and making a frame sets one attribute instead of
    the twelve of ``can.Message.__init__``. A plain can.Message to everything that reads
    it: python-can, cantools, the tests."""

    def init(self: can.Message, data: bytearray) -> None:
        self.data = data

    fields = {
        "timestamp": 0.0, "arbitration_id": frame_id, "is_extended_id": False,
        "is_remote_frame": False, "is_error_frame": False, "channel": None, "dlc": length,
        "is_fd": False, "is_rx": True, "bitrate_switch": False, "error_state_indicator": False,
    }  # fmt: skip
    return type(name, (can.Message,), {"__init__": init, **fields})


class FrameCodec(NamedTuple):
    """One message's frame path (:func:`compile_frame`)."""

    #: signals → can.Message (counter advanced, CRC in byte 0), or EncodeError/ValueError.
    encode: Callable[[dict[str, Any]], can.Message]
    #: payload word → the signals (a dict), or (kind, text) for a frame to refuse.
    decode: Callable[[int], dict[str, Any] | tuple[str, str]]


def compile_frame(spec: MessageSpec, strict: bool) -> FrameCodec:
    """:meth:`Codec.encode` and the per-message part of :meth:`Codec.receive` for one
    message. ``strict``: the signals must be exactly the message's (the optional ones may be
    left out) and in range, else EncodeError; not ``strict``: values are clipped to the
    DBC's range."""
    msg = spec.message
    env: dict[str, Any] = {
        "EncodeError": cantools.database.EncodeError, "round": round, "min": min, "max": max,
        "Frame": frame_class(msg.frame_id, msg.length, msg.name), "bytearray": bytearray,
        "CRC": e2e.word_crc, "DATA_ID": spec.data_id, "COUNTER": [-1],
        "REQUIRED": spec.names - set(spec.optional), "ALL": spec.names | {"Crc", "Counter"},
        "EXPECTED": sorted(spec.names), "sorted": sorted,
        "BAD_CRC": ("bad_crc", f"{msg.name}: CRC mismatch"), **constants(spec.fields),
    }  # fmt: skip
    ranges = {sig: (lo, hi, tol) for sig, lo, hi, tol in spec.caller_ranges}
    rx = {sig: (lo, hi) for sig, lo, hi, _ in spec.rx_ranges}
    enc = ["def encode(s):"]
    if strict:
        enc += [
            "    if not ALL.issuperset(s) or not REQUIRED.issubset(s):",
            f"        raise EncodeError(f'{msg.name}: signals {{sorted(s)}}, "
            "expected {EXPECTED}')",
        ]
    enc += ["    n = (COUNTER[0] + 1) & 0xF", "    COUNTER[0] = n", "    w = 0"]
    dec = ["def decode(w):", "    if CRC(w, DATA_ID) != w & 0xFF:", "        return BAD_CRC"]
    out = []
    for k, f in enumerate(spec.fields):
        if f.name == "Counter":
            enc.append(f"    w |= (n & {f.mask}) << {f.start}")
        elif f.name != "Crc":  # the Crc field is 0 while packing: byte 0 gets the CRC
            enc += _encode_field(env, f, k, ranges.get(f.name), strict)
        dec += load_lines(f, k)
        if f.name in rx:
            env[f"RL{k}"], env[f"RH{k}"] = rx[f.name]
            dec += [
                f"    if not RL{k} <= v{k} <= RH{k}:",
                f"        return ('out_of_range', f'{msg.name}.{f.name} = {{v{k}}} out of range')",
            ]
        out.append(f"{f.name!r}: v{k}")
    for sig, known in spec.choices:
        k = next(i for i, f in enumerate(spec.fields) if f.name == sig)
        env[f"C{k}"] = known
        dec += [
            f"    if v{k} not in C{k}:",
            f"        return ('unknown_value', f'{msg.name}.{sig} = {{v{k}}} is not in the DBC')",
        ]
    enc.append("    w |= CRC(w, DATA_ID)")  # byte 0 was left zero for it
    enc.append(f"    return Frame(bytearray(w.to_bytes({msg.length}, 'little')))")
    dec.append("    return {" + ", ".join(out) + "}")
    exec("\n".join(enc) + "\n\n" + "\n".join(dec), env)
    return FrameCodec(env["encode"], env["decode"])


def _encode_field(
    env: dict[str, Any], f: Field, k: int, rng: tuple[float, float, float] | None, strict: bool
) -> list[str]:
    """The statements that take a caller's value of field ``k`` into the word: its default
    if optional, the range rule (refused, or clipped), the store."""
    if f.name in OPTIONAL_SIGNALS:
        env[f"D{k}"] = OPTIONAL_SIGNALS[f.name]
        lines = [f"    x = s.get({f.name!r}, D{k})"]
    else:
        lines = [f"    x = s[{f.name!r}]"]
    if rng is not None:
        lo, hi, tol = rng
        env[f"L{k}"], env[f"H{k}"], env[f"LT{k}"], env[f"HT{k}"] = lo, hi, lo - tol, hi + tol
        lines.append(f"    if not LT{k} <= x <= HT{k}:")
        if strict:
            lines.append(
                f'        raise EncodeError(f\'Expected signal "{f.name}" value in '
                f'[{{L{k}}}, {{H{k}}}] in message "{env["Frame"].__name__}", but got {{x}}.\')'
            )
        else:  # NaN fails the test above and stays NaN (round() then refuses it)
            lines.append(f"        x = min(max(x, L{k}), H{k})")
    fits = rng is not None and range_fits_field(f, *rng)
    return lines + store_lines(f, k, check=not fits)
