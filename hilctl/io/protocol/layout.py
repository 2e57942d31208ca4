"""A DBC message's bit layout, precompiled: each signal's place in the 64-bit little-endian
payload word, with cantools' own conversion and rounding, so that the 1 kHz loop packs and
unpacks a frame as one integer of shifts and masks instead of cantools' per-call bit
packing. tests/codec/test_can_layout.py holds it equal to cantools' encode and decode on every
message, over the whole range of every signal and on arbitrary payloads.

The code of a layout is written out as straight-line statements, one per signal and no loop,
as :mod:`dataclasses` writes its ``__init__``: :func:`store_lines` and :func:`load_lines`
give a field's statements, :func:`compile_layout` and :mod:`.frames` put them together.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import cantools
from cantools.database.can import Message

from hilctl.errors import ConfigError

#: How a field's physical value becomes its raw integer (cantools' own rules, inlined).
IDENTITY, LINEAR, CANTOOLS = 0, 1, 2


class Field(NamedTuple):
    """One signal's place in the 64-bit little-endian payload word, from the DBC."""

    name: str
    start: int
    mask: int  # (1 << length) - 1
    sign_bit: int  # 1 << (length - 1) if signed, else 0
    raw_min: int  # what the field holds
    raw_max: int
    scale: Any  # int or float, as cantools' conversion has it (its decode keeps the type)
    offset: Any
    rule: int  # IDENTITY: round(v); LINEAR: round((v − offset) / scale); else to_raw(v)
    to_raw: Callable[[float], int | float]  # cantools' conversion


def layout(msg: Message) -> tuple[Field, ...]:
    """The message's layout. Only little-endian integer signals (all of this DBC's);
    anything else is refused (ConfigError) when the codec is built.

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
            rule = IDENTITY
        elif kind == "LinearConversion":
            rule = LINEAR
        else:
            rule = CANTOOLS
        mask = (1 << sig.length) - 1
        sign = 1 << (sig.length - 1) if sig.is_signed else 0
        lo, hi = (-sign, sign - 1) if sign else (0, mask)
        out.append(
            Field(sig.name, sig.start, mask, sign, lo, hi, conv.scale, conv.offset, rule,
                  conv.numeric_scaled_to_raw)
        )  # fmt: skip
    return tuple(out)


def field_span(sig: Any) -> tuple[float, float]:
    """The physical values at a signal's raw field's two extremes."""
    bits = sig.length
    lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if sig.is_signed else (0, 2**bits - 1)
    scale, offset = float(sig.conversion.scale), float(sig.conversion.offset)
    return lo * scale + offset, hi * scale + offset


def range_fits_field(f: Field, lo: float, hi: float, tol: float) -> bool:
    """Whether every value that passes the range rule (within ``tol`` of [lo, hi], or
    clipped to it) becomes a raw integer its field holds, so that encode need not check it:
    rounding and correctly rounded arithmetic are monotonic, so the two ends decide."""
    if f.rule == CANTOOLS or not (math.isfinite(lo) and math.isfinite(hi)):
        return False
    if f.rule == IDENTITY:
        ends = [round(lo - tol), round(hi + tol)]
    else:
        ends = [round((lo - tol - f.offset) / f.scale), round((hi + tol - f.offset) / f.scale)]
    return f.raw_min <= min(ends) and max(ends) <= f.raw_max


def store_lines(f: Field, k: int, check: bool) -> list[str]:
    """Statements that put field ``k``'s value ``x`` into the payload word ``w`` (its
    constants bound as ``S{k}``, ``O{k}``, ``T{k}``): cantools' rounding, and (``check``)
    an EncodeError for a raw value the field cannot hold."""
    raw = {
        IDENTITY: "round(x)",
        LINEAR: f"round((x - O{k}) / S{k})",
        CANTOOLS: f"int(T{k}(x))",
    }[f.rule]
    lines = [f"    r = {raw}"]
    if check:
        lines += [
            f"    if not {f.raw_min} <= r <= {f.raw_max}:",
            f"        raise EncodeError(f'{f.name} = {{x}} does not fit its field')",
        ]
    return [*lines, f"    w |= (r & {f.mask}) << {f.start}"]


def load_lines(f: Field, k: int) -> list[str]:
    """Statements that leave field ``k``'s value in ``v{k}``, from the payload word ``w``:
    the raw integer, its sign, then cantools' scaling (an identity field's value is its raw
    integer, as cantools' ``raw_to_scaled`` returns it)."""
    lines = [f"    r{k} = (w >> {f.start}) & {f.mask}"]
    if f.sign_bit:
        lines += [f"    if r{k} & {f.sign_bit}:", f"        r{k} -= {f.mask + 1}"]
    return [*lines, f"    v{k} = r{k}" if f.rule == IDENTITY else f"    v{k} = r{k} * S{k} + O{k}"]


def constants(fields: tuple[Field, ...]) -> dict[str, Any]:
    """Each field's scale, offset and conversion under the names the lines use. Bound as
    they are, never printed, so that no float is rounded on the way."""
    env: dict[str, Any] = {}
    for k, f in enumerate(fields):
        env[f"S{k}"], env[f"O{k}"], env[f"T{k}"] = f.scale, f.offset, f.to_raw
    return env


class Packer(NamedTuple):
    """A message's layout compiled to two functions: ``pack(values) → payload word`` and
    ``unpack(word) → values``."""

    pack: Callable[[dict[str, Any]], int]
    unpack: Callable[[int], dict[str, Any]]


def compile_layout(fields: tuple[Field, ...]) -> Packer:
    """``pack`` is cantools' ``Message.encode`` with ``strict=False`` (a value whose raw
    field cannot hold it is an EncodeError); ``unpack`` is ``Message.decode`` with
    ``decode_choices=False``: the same values of the same types."""
    env: dict[str, Any] = {
        "EncodeError": cantools.database.EncodeError, "round": round, **constants(fields)
    }  # fmt: skip
    pack = ["def pack(v):", "    w = 0"]
    unpack = ["def unpack(w):"]
    for k, f in enumerate(fields):
        pack += [f"    x = v[{f.name!r}]", *store_lines(f, k, check=True)]
        unpack += load_lines(f, k)
    pack.append("    return w")
    unpack.append(
        "    return {" + ", ".join(f"{f.name!r}: v{k}" for k, f in enumerate(fields)) + "}"
    )
    exec("\n".join(pack) + "\n\n" + "\n".join(unpack), env)
    return Packer(env["pack"], env["unpack"])
