"""FBG frame codecs (spec §4): the project's serial frame and the Hyperion peak message.

Pure byte work, no I/O. CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection,
xorout 0) is the standard library's ``binascii.crc_hqx`` started at 0xFFFF.

Serial frame, little-endian::

    AA 55 | u16 length | u32 sequence | u64 timestamp_ns | u8 C | u8 G | C·G × i32 fm | u16 CRC

``length`` counts the bytes from the sequence to the last wavelength (14 + 4·C·G); the CRC
covers every byte from ``length`` to the last wavelength. Wavelengths are femtometres
(1 fm = 1e-6 nm), channel-major, gratings in the order of the configured positions.
"""

from __future__ import annotations

import binascii
import itertools
import struct
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from hilctl.errors import ProtocolError

SYNC = b"\xaa\x55"
_HEAD = struct.Struct("<IQBB")  # sequence, timestamp, C, G
HEAD_BYTES = _HEAD.size  # 14
#: The largest payload accepted: 16 channels × 64 gratings. Longer "lengths" are corrupt.
MAX_PAYLOAD = HEAD_BYTES + 4 * 16 * 64
FM_PER_NM = 1_000_000


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value of b"123456789" is 0x29B1)."""
    return binascii.crc_hqx(data, 0xFFFF)


class WavelengthFrame(NamedTuple):
    """One demodulator frame: wavelengths in nm, shape (channels, gratings). A NamedTuple:
    one is made every 1 ms cycle, at a quarter of a frozen dataclass's cost."""

    sequence: int
    timestamp_ns: int
    wavelengths_nm: NDArray[np.float64]

    @property
    def channels(self) -> int:
        return int(self.wavelengths_nm.shape[0])

    @property
    def gratings(self) -> int:
        return int(self.wavelengths_nm.shape[1])


def encode_serial(frame: WavelengthFrame) -> bytes:
    """The serial frame of ``frame``; wavelengths rounded to whole femtometres."""
    wl = np.asarray(frame.wavelengths_nm, dtype=np.float64)
    c, g = wl.shape
    fm = np.rint(np.nan_to_num(wl, nan=0.0) * FM_PER_NM)
    if np.any((fm < -(2**31)) | (fm > 2**31 - 1)):
        raise ProtocolError("wavelength does not fit an int32 in fm", code="range")
    body = (
        _HEAD.pack(frame.sequence & 0xFFFFFFFF, frame.timestamp_ns, c, g)
        + fm.astype("<i4").tobytes()
    )
    length = struct.pack("<H", len(body))
    crc = crc16_ccitt_false(length + body)
    return SYNC + length + body + struct.pack("<H", crc)


def decode_serial(buf: bytes | bytearray | memoryview) -> WavelengthFrame:
    """Decode exactly one serial frame; raises :class:`ProtocolError` with a code
    (``sync``, ``length``, ``crc``)."""
    mv = memoryview(buf)
    if len(mv) < 4 or bytes(mv[:2]) != SYNC:
        raise ProtocolError("no AA 55 sync at frame start", code="sync")
    (length,) = struct.unpack_from("<H", mv, 2)
    if not _length_ok(length) or len(mv) != 6 + length:
        raise ProtocolError(f"bad length {length}", code="length")
    return _decode_body(mv, length)


def _length_ok(length: int) -> bool:
    return HEAD_BYTES <= length <= MAX_PAYLOAD and (length - HEAD_BYTES) % 4 == 0


def _decode_body(mv: memoryview, length: int) -> WavelengthFrame:
    (crc,) = struct.unpack_from("<H", mv, 4 + length)
    if crc16_ccitt_false(mv[2 : 4 + length]) != crc:
        raise ProtocolError("CRC mismatch", code="crc")
    seq, ts, c, g = _HEAD.unpack_from(mv, 4)
    if HEAD_BYTES + 4 * c * g != length:
        raise ProtocolError(f"length {length} does not match {c}×{g} gratings", code="length")
    fm = np.frombuffer(mv, dtype="<i4", count=c * g, offset=4 + HEAD_BYTES)
    return WavelengthFrame(seq, ts, (fm.astype(np.float64) / FM_PER_NM).reshape(c, g))


@dataclass
class StreamCounters:
    """What a streaming decoder saw. ``lost_sync`` counts resynchronisations (each run of
    skipped bytes once); ``skipped_bytes`` the bytes thrown away."""

    frames: int = 0
    bad_crc: int = 0
    bad_length: int = 0
    lost_sync: int = 0
    skipped_bytes: int = 0


class SerialStreamDecoder:
    """Frames from arbitrary byte chunks, resynchronising on AA 55 (never raises).

    A candidate frame that fails its length or CRC check gives up only its first sync byte,
    so a real frame that starts inside it is still found.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.counters = StreamCounters()
        self._skipping = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[WavelengthFrame]:
        self._buf += data
        out: list[WavelengthFrame] = []
        buf = self._buf
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                # Keep a trailing 0xAA: it may be the first half of a sync. Not one that
                # ends the frame just decoded (a CRC whose high byte is 0xAA): that byte is
                # spent, and keeping it made the next frame's sync look like lost sync.
                keep = 1 if n > pos and buf[n - 1] == 0xAA else 0
                self._skip(n - keep - pos)
                pos = n - keep
                break
            self._skip(start - pos)
            pos = start
            if n - pos < 4:
                break
            (length,) = struct.unpack_from("<H", buf, pos + 2)
            if not _length_ok(length):
                self.counters.bad_length += 1
                self._skip(1)
                pos += 1
                continue
            end = pos + 6 + length
            if end > n:
                break
            try:
                frame = _decode_body(memoryview(bytes(buf[pos:end])), length)
            except ProtocolError as err:
                if err.code == "crc":
                    self.counters.bad_crc += 1
                else:
                    self.counters.bad_length += 1
                self._skip(1)
                pos += 1
                continue
            self._skipping = False
            self.counters.frames += 1
            out.append(frame)
            pos = end
        del buf[:pos]
        return out

    def _skip(self, count: int) -> None:
        if count <= 0:
            return
        if not self._skipping:
            self.counters.lost_sync += 1
            self._skipping = True
        self.counters.skipped_bytes += count


# ------------------------------------------------------------------------------- Hyperion
_RESPONSE = struct.Struct("<BBHI")  # status, type, message length, content length
_PEAK_HEADER = struct.Struct("<HHIQII")  # length, version, reserved, serial, ts s, ts ns
HYPERION_PORT = 51972


@dataclass(frozen=True)
class PeakMessage:
    """A Hyperion peak-stream message: detected peaks (nm) per channel."""

    serial_number: int
    timestamp_ns: int
    peaks_nm: tuple[NDArray[np.float64], ...]


def encode_hyperion(msg: PeakMessage, version: int = 1) -> bytes:
    counts = np.array([p.size for p in msg.peaks_nm], dtype="<i2")
    waves = (
        np.concatenate([np.asarray(p, "<f8") for p in msg.peaks_nm])
        if msg.peaks_nm
        else (np.empty(0, "<f8"))
    )
    ts_s, ts_ns = divmod(msg.timestamp_ns, 1_000_000_000)
    header = _PEAK_HEADER.pack(_PEAK_HEADER.size, version, 0, msg.serial_number, ts_s, ts_ns)
    content = header + counts.tobytes() + waves.astype("<f8").tobytes()
    return _RESPONSE.pack(0, 0, 0, len(content)) + content


class HyperionStreamDecoder:
    """Peak messages from a TCP byte stream with ``channels`` channels per message.

    A message whose sizes do not add up, or whose status is not 0, is counted in
    ``bad_length`` and skipped by its declared content length; a declared length above
    ``max_content`` means the stream is lost (raises :class:`ProtocolError`, code ``sync``):
    TCP gives no sync to find again, so the adapter must reconnect.
    """

    def __init__(self, channels: int, max_content: int = 1 << 20) -> None:
        self.channels = channels
        self.max_content = max_content
        self._buf = bytearray()
        self.counters = StreamCounters()

    def feed(self, data: bytes | bytearray | memoryview) -> list[PeakMessage]:
        self._buf += data
        out: list[PeakMessage] = []
        buf = self._buf
        pos = 0
        while len(buf) - pos >= _RESPONSE.size:
            status, _type, msg_len, content_len = _RESPONSE.unpack_from(buf, pos)
            total = _RESPONSE.size + msg_len + content_len
            if content_len > self.max_content:
                del buf[:pos]
                raise ProtocolError(
                    f"Hyperion content length {content_len} is not credible", code="sync"
                )
            if len(buf) - pos < total:
                break
            body = memoryview(bytes(buf[pos + _RESPONSE.size + msg_len : pos + total]))
            pos += total
            msg = self._parse(body) if status == 0 else None
            if msg is None:
                self.counters.bad_length += 1
                continue
            self.counters.frames += 1
            out.append(msg)
        del buf[:pos]
        return out

    def _parse(self, body: memoryview) -> PeakMessage | None:
        need = _PEAK_HEADER.size + 2 * self.channels
        if len(body) < need:
            return None
        hlen, _ver, _res, serial, ts_s, ts_ns = _PEAK_HEADER.unpack_from(body, 0)
        if hlen != _PEAK_HEADER.size:
            return None
        counts = struct.unpack_from(f"<{self.channels}h", body, _PEAK_HEADER.size)
        total = sum(counts)
        if min(counts) < 0 or len(body) != need + 8 * total:
            return None
        waves = np.frombuffer(body, "<f8", total, need).astype(np.float64)
        edges = [0, *itertools.accumulate(counts)]
        peaks = tuple(waves[a:b] for a, b in itertools.pairwise(edges))
        return PeakMessage(serial, ts_s * 1_000_000_000 + ts_ns, peaks)


def assign_peaks(
    peaks_nm: tuple[NDArray[np.float64], ...], center_nm: NDArray[np.float64], band_nm: float
) -> NDArray[np.float64]:
    """Wavelengths (C×G) from detected peaks: per grating, the peak nearest its λ0 within
    ±``band_nm``; NaN where none is (a flagged frame downstream)."""
    c, g = center_nm.shape
    out = np.full((c, g), np.nan)
    for ch in range(min(c, len(peaks_nm))):
        p = peaks_nm[ch]
        if p.size:
            _nearest_peaks(p, center_nm[ch], band_nm, out[ch])
    return out


@numba.njit(cache=True)
def _nearest_peaks(peaks: NDArray[np.float64], centers: NDArray[np.float64], band: float,
                   out: NDArray[np.float64]) -> None:  # fmt: skip
    """out[g] = the peak nearest centers[g] if within ±band (else left as it is)."""
    for g in range(centers.size):
        best = np.inf
        value = np.nan
        for k in range(peaks.size):
            d = abs(peaks[k] - centers[g])
            if d < best:
                best = d
                value = peaks[k]
        if best <= band:
            out[g] = value
