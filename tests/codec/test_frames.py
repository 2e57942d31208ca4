"""Tier (b): byte-exact codecs and property-based tests of the streaming decoders."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hilctl.core.frames import (
    HyperionStreamDecoder,
    PeakMessage,
    SerialStreamDecoder,
    WavelengthFrame,
    assign_peaks,
    crc16_ccitt_false,
    decode_serial,
    encode_hyperion,
    encode_serial,
)
from hilctl.errors import ProtocolError


def test_crc_check_value() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1


def _hand_built(seq: int, ts: int, fm: list[list[int]]) -> bytes:
    c, g = len(fm), len(fm[0])
    body = struct.pack("<IQBB", seq, ts, c, g) + b"".join(
        struct.pack("<i", v) for row in fm for v in row
    )
    length = struct.pack("<H", 14 + 4 * c * g)
    # CRC-16/CCITT-FALSE bit by bit, independent of the library call.
    crc = 0xFFFF
    for byte in length + body:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return b"\xaa\x55" + length + body + struct.pack("<H", crc)


def test_serial_frame_byte_exact() -> None:
    fm = [
        [1_530_000_123, 1_540_000_000, 1_550_123_456],
        [1_530_100_000, 1_539_999_999, 1_550_000_001],
    ]
    expected = _hand_built(7, 123_456_789_012, fm)
    frame = WavelengthFrame(7, 123_456_789_012, np.asarray(fm, dtype=float) / 1e6)
    assert encode_serial(frame) == expected
    assert expected[:4] == b"\xaa\x55\x26\x00"  # length 14 + 24 = 38
    back = decode_serial(expected)
    assert (back.sequence, back.timestamp_ns) == (7, 123_456_789_012)
    assert np.array_equal(np.rint(back.wavelengths_nm * 1e6), np.asarray(fm))


@pytest.mark.parametrize(
    ("mutate", "code"),
    [
        (lambda b: b[:-1] + bytes([b[-1] ^ 1]), "crc"),
        (lambda b: b"\x00" + b[1:], "sync"),
        (lambda b: b[:2] + b"\x0f\x00" + b[4:], "length"),
    ],
)
def test_serial_decode_errors(mutate, code) -> None:  # type: ignore[no-untyped-def]
    good = _hand_built(1, 2, [[1_530_000_000]] * 3)
    with pytest.raises(ProtocolError) as info:
        decode_serial(mutate(good))
    assert info.value.code == code


def test_hyperion_message_byte_exact() -> None:
    msg = PeakMessage(
        4321, 5_000_000_007, (np.array([1530.0, 1540.5]), np.array([1550.25]), np.empty(0))
    )
    content = (
        struct.pack("<HHIQII", 24, 1, 0, 4321, 5, 7)
        + struct.pack("<hhh", 2, 1, 0)
        + (struct.pack("<ddd", 1530.0, 1540.5, 1550.25))
    )
    expected = struct.pack("<BBHI", 0, 0, 0, len(content)) + content
    assert encode_hyperion(msg) == expected
    (back,) = HyperionStreamDecoder(3).feed(expected)
    assert back.serial_number == 4321 and back.timestamp_ns == 5_000_000_007
    assert [p.tolist() for p in back.peaks_nm] == [[1530.0, 1540.5], [1550.25], []]


def test_assign_peaks_nearest_within_band() -> None:
    centers = np.array([[1530.0, 1540.0], [1530.0, 1540.0]])
    peaks = (np.array([1529.7, 1541.1, 1560.0]), np.array([1533.0]))
    wl = assign_peaks(peaks, centers, 2.5)
    assert wl[0].tolist() == [1529.7, 1541.1]  # 1560.0 is near no grating: left out
    # Channel 1's only peak is 3 nm from 1530 and 7 nm from 1540: outside the ±2.5 nm band
    # of both, so both gratings have no peak.
    assert np.isnan(wl[1]).all()
    wide = assign_peaks(peaks, centers, 3.5)
    assert wide[1, 0] == 1533.0 and np.isnan(wide[1, 1])
    assert np.isnan(assign_peaks(peaks, centers, 0.1)).sum() == 4


frames_st = st.lists(
    st.tuples(
        st.integers(0, 2**32 - 1),
        st.integers(0, 2**63 - 1),
        st.integers(1, 4),
        st.integers(1, 6),
        st.integers(-(2**31), 2**31 - 1),
    ),
    min_size=1,
    max_size=8,
)


def _frame(seq: int, ts: int, c: int, g: int, v: int) -> WavelengthFrame:
    return WavelengthFrame(seq, ts, np.full((c, g), v / 1e6))


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=600), cut=st.integers(1, 64))
def test_stream_decoder_never_raises(data: bytes, cut: int) -> None:
    dec = SerialStreamDecoder()
    for i in range(0, len(data), cut):
        dec.feed(data[i : i + cut])
    c = dec.counters
    assert c.skipped_bytes <= len(data)


@settings(max_examples=200, deadline=None)
@given(
    frames=frames_st,
    garbage=st.lists(st.binary(max_size=40), min_size=1, max_size=9),
    cuts=st.lists(st.integers(1, 97), min_size=1, max_size=20),
)
# The first frame's CRC ends in 0xAA, the next frame's AA 55 follows at once, fed a byte at a
# time: the decoder kept the spent 0xAA and counted a lost sync.
@example(frames=[(2958, 249788119, 4, 5, 43113), (0, 0, 1, 1, 0)], garbage=[b""], cuts=[1])
def test_stream_decoder_recovers_every_frame_after_garbage(frames, garbage, cuts) -> None:  # type: ignore[no-untyped-def]
    parts = []
    for i, f in enumerate(frames):
        parts.append(garbage[i % len(garbage)])
        parts.append(encode_serial(_frame(*f)))
    stream = b"".join(parts)
    dec = SerialStreamDecoder()
    out = []
    pos, k = 0, 0
    while pos < len(stream):
        step = cuts[k % len(cuts)]
        out += dec.feed(stream[pos : pos + step])
        pos += step
        k += 1
    got = [(f.sequence, f.timestamp_ns, f.channels, f.gratings) for f in out]
    want = [(s, t, c, g) for s, t, c, g, _ in frames]
    assert got == want
    assert dec.counters.frames == len(frames)
    assert dec.counters.skipped_bytes == sum(
        len(garbage[i % len(garbage)]) for i in range(len(frames))
    )


def test_stream_decoder_counts_each_kind_separately() -> None:
    good = encode_serial(_frame(1, 1, 3, 6, 1_540_000_000))
    corrupt = bytearray(good)
    corrupt[10] ^= 0xFF
    bad_length = b"\xaa\x55\x01\x00"
    dec = SerialStreamDecoder()
    out = dec.feed(b"junk" + bytes(corrupt) + bad_length + good)
    assert len(out) == 1
    c = dec.counters
    assert (c.bad_crc, c.bad_length, c.frames) == (1, 1, 1)
    assert c.lost_sync >= 1 and c.skipped_bytes == 4 + len(corrupt) + len(bad_length)


@settings(max_examples=100, deadline=None)
@given(
    peaks=st.lists(st.lists(st.floats(1500, 1600), max_size=5), min_size=4, max_size=4),
    cut=st.integers(1, 50),
    n=st.integers(1, 5),
)
def test_hyperion_stream_roundtrip_any_chunking(peaks, cut, n) -> None:  # type: ignore[no-untyped-def]
    msg = PeakMessage(9, 123, tuple(np.asarray(p) for p in peaks))
    stream = encode_hyperion(msg) * n
    dec = HyperionStreamDecoder(4)
    out = []
    for i in range(0, len(stream), cut):
        out += dec.feed(stream[i : i + cut])
    assert len(out) == n
    assert [p.tolist() for p in out[-1].peaks_nm] == peaks


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=300))
def test_hyperion_decoder_only_raises_protocol_error(data: bytes) -> None:
    dec = HyperionStreamDecoder(4, max_content=4096)
    try:
        dec.feed(data)
    except ProtocolError as err:
        assert err.code == "sync"
