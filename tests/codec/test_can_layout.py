"""The codec's precompiled layouts against cantools, the reference: every message of the DBC,
the whole range of every signal, arbitrary payloads."""

from __future__ import annotations

import math

import cantools
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hilctl.dbc import shipped_database
from hilctl.io.protocol import DATA_IDS as DATA_IDS_OF
from hilctl.io.protocol import Codec, profile2_crc
from hilctl.io.protocol.frames import compile_frame

DB = shipped_database()
MESSAGES = [m.name for m in DB.messages]
CODEC = Codec.load()


def _values(draw: st.DrawFn, name: str) -> dict[str, float]:
    """Physical values for every signal of ``name``: anywhere in the DBC's range (floats,
    which cantools rounds), or exactly on a raw step, or on the range's ends."""
    out: dict[str, float] = {}
    for sig in DB.get_message_by_name(name).signals:
        lo, hi = float(sig.minimum), float(sig.maximum)
        raw_lo = math.ceil((lo - sig.offset) / sig.scale)
        raw_hi = math.floor((hi - sig.offset) / sig.scale)
        out[sig.name] = draw(
            st.one_of(
                st.floats(lo, hi, allow_nan=False),
                st.integers(raw_lo, raw_hi).map(lambda r, s=sig: r * s.scale + s.offset),
                st.sampled_from([lo, hi]),
            )
        )
    return out


@settings(max_examples=400, deadline=None)
@given(data=st.data(), name=st.sampled_from(MESSAGES))
def test_pack_is_cantools_encode(data: st.DataObject, name: str) -> None:
    msg = DB.get_message_by_name(name)
    values = _values(data.draw, name)
    word = CODEC.specs[name].packer.pack(values)
    assert word.to_bytes(msg.length, "little") == msg.encode(values, strict=False)


@settings(max_examples=400, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8), name=st.sampled_from(MESSAGES))
@example(payload=b"\xff" * 8, name="DriveCommand")  # every signed field at its minimum raw
@example(payload=b"\x00\x00\x00\x00\x00\x80\xff\xff", name="DriveStatus")
def test_unpack_is_cantools_decode(payload: bytes, name: str) -> None:
    msg = DB.get_message_by_name(name)
    ours = CODEC.specs[name].packer.unpack(int.from_bytes(payload, "little"))
    theirs = msg.decode(payload, decode_choices=False, scaling=True)
    assert ours == theirs
    assert [type(v) for v in ours.values()] == [type(theirs[k]) for k in ours]


@settings(max_examples=200, deadline=None)
@given(data=st.data(), name=st.sampled_from(MESSAGES))
def test_codec_frames_are_the_ones_cantools_makes(data: st.DataObject, name: str) -> None:
    """A whole frame (counter and CRC included) as cantools would encode it, and its
    receipt gives back the values cantools decodes."""
    values = {k: v for k, v in _values(data.draw, name).items() if k not in ("Crc", "Counter")}
    tx, rx = Codec.load(), Codec.load()
    frame = tx.encode(name, values)
    msg = DB.get_message_by_name(name)
    expected = bytearray(msg.encode({**values, "Crc": 0, "Counter": 0}, strict=False))
    expected[0] = profile2_crc(expected, tx.specs[name].data_id)
    assert bytes(frame.data) == bytes(expected)
    got = rx.receive(frame)
    decoded = msg.decode(bytes(frame.data), decode_choices=False)
    if got is None:  # refused only for a value the DBC's value table does not list
        assert rx.counters.unknown_value == 1
    else:
        assert got == (name, decoded)


def test_a_value_its_field_cannot_hold_is_refused() -> None:
    pack = CODEC.specs["DriveCommand"].packer.pack
    values = {"Crc": 0, "Counter": 0, "Enable": 1, "FaultReset": 0, "FrameTick": 0}
    with pytest.raises(cantools.database.EncodeError):
        pack({**values, "SetpointMm": 90.0})  # 24 signed bits (cantools: OverflowError)
    with pytest.raises(ValueError):
        pack({**values, "SetpointMm": math.nan})


@settings(max_examples=200, deadline=None)
@given(data=st.data(), name=st.sampled_from(MESSAGES))
def test_a_clipping_codec_sends_what_cantools_makes_of_the_clipped_values(
    data: st.DataObject, name: str
) -> None:
    """firmware_sim's codec (``strict=False``) clips a value beyond the DBC's range to it,
    then encodes as cantools does."""
    msg = DB.get_message_by_name(name)
    values: dict[str, float] = {}
    for sig in msg.signals:
        if sig.name in ("Crc", "Counter"):
            continue
        lo, hi = float(sig.minimum), float(sig.maximum)
        width = hi - lo
        values[sig.name] = data.draw(
            st.floats(lo - 3 * width, hi + 3 * width, allow_nan=False), label=sig.name
        )
    frame = Codec.load(strict=False).encode(name, values)
    clipped = {
        k: min(max(v, float(msg.get_signal_by_name(k).minimum)),
               float(msg.get_signal_by_name(k).maximum))
        for k, v in values.items()
    }  # fmt: skip
    expected = bytearray(msg.encode({**clipped, "Crc": 0, "Counter": 0}, strict=False))
    expected[0] = profile2_crc(expected, DATA_IDS_OF[name])
    assert bytes(frame.data) == bytes(expected)


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8), name=st.sampled_from(MESSAGES))
@example(payload=b"\x00" * 8, name="Sync")
@example(payload=b"\xff" * 8, name="EmergencyStop")
def test_the_compiled_crc_is_profile2s(payload: bytes, name: str) -> None:
    """A compiled decoder takes exactly the frames whose byte 0 is profile 2's CRC over the
    rest (whatever their values: a refusal for range is not a refusal for the CRC)."""
    data_id = DATA_IDS_OF[name]
    decode = compile_frame(CODEC.specs[name], strict=True).decode
    good = bytes([profile2_crc(payload, data_id)]) + payload[1:]
    bad = bytes([good[0] ^ 0x5A]) + payload[1:]
    assert decode(int.from_bytes(good, "little")) != ("bad_crc", f"{name}: CRC mismatch")
    assert decode(int.from_bytes(bad, "little")) == ("bad_crc", f"{name}: CRC mismatch")


def test_a_strict_codec_takes_exactly_the_messages_signals() -> None:
    codec = Codec.load()
    codec.encode("DriveCommand", {"Enable": 1, "SetpointMm": 0.5})  # optional ones left out
    with pytest.raises(cantools.database.EncodeError, match="expected"):
        codec.encode("DriveCommand", {"Enable": 1, "SetpointMm": 0.5, "Speed": 1.0})
    with pytest.raises(cantools.database.EncodeError, match="expected"):
        codec.encode("DriveCommand", {"Enable": 1})
    with pytest.raises(cantools.database.EncodeError, match="SetpointMm"):
        codec.encode("DriveCommand", {"Enable": 1, "SetpointMm": 1e6})  # beyond the range


def test_a_codec_frame_is_the_can_message_python_can_would_make() -> None:
    """Each message's frames (its own can.Message subclass, the constant fields class
    attributes) read as the can.Message made with python-can's constructor, field by field;
    a field set on one frame is that frame's alone."""
    import can

    codec = Codec.load(strict=False)
    made_by: dict[str, tuple[can.Message, dict[str, int]]] = {}
    for name in codec.specs:
        signals = {
            s.name: 0 for s in codec.message(name).signals if s.name not in ("Crc", "Counter")
        }
        frame = codec.encode(name, signals)
        made = can.Message(
            arbitration_id=codec.message(name).frame_id, is_extended_id=False, data=frame.data
        )
        assert isinstance(frame, can.Message)
        for slot in (s for s in can.Message.__slots__ if s != "__weakref__"):
            assert getattr(frame, slot) == getattr(made, slot), (name, slot)
        made_by[name] = frame, signals
    frame, signals = made_by["DriveCommand"]
    frame.timestamp, frame.is_rx = 2.5, False
    again = codec.encode("DriveCommand", signals)
    assert (frame.timestamp, frame.is_rx) == (2.5, False)
    assert (again.timestamp, again.is_rx) == (0.0, True)
