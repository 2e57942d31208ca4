"""AUTOSAR E2E Profile 2, as every frame of the DBC carries it: byte 0 is the CRC-8/AUTOSAR
(poly 0x2F, init 0xFF, xorout 0xFF) over bytes 1..7 and the message's data ID, byte 1's low
nibble the alive counter (cantools' ``compute_profile2_crc`` is the reference; the tests
hold the two equal).

The CRC is defined once, by its byte table (:func:`crc8_autosar`). The 1 kHz loop takes it
through :func:`word_crc`, the same CRC over a frame's 64-bit payload word in four table
look-ups: the CRC is linear over GF(2), so each payload byte's share is the byte table
applied once per step it goes through, and pairs of bytes share a 16-bit table.
"""

from __future__ import annotations

#: E2E data ID per message (one byte, distinct so that a frame under the wrong ID fails).
DATA_IDS: dict[str, int] = {
    "EmergencyStop": 0x11, "Sync": 0x22, "DriveCommand": 0x33, "DriveStatus": 0x44,
    "StageCommand": 0x55, "StageStatus": 0x66, "HeartbeatHilctl": 0x77, "HeartbeatFwsim": 0x88,
    "EndEffectorIdentity": 0x99, "IdentityRequest": 0xAA,
}  # fmt: skip
#: A counter may advance by at most this much (frames lost in between are tolerated).
MAX_COUNTER_DELTA = 3
#: Every protected frame is this long (Profile 2 as this DBC uses it: classic CAN, 8 bytes).
PAYLOAD_BYTES = 8
_POLY, _INIT, _XOROUT = 0x2F, 0xFF, 0xFF


def _byte_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return table


_TABLE = _byte_table()


def crc8_autosar(data: bytes | bytearray) -> int:
    """CRC-8/AUTOSAR of ``data`` (the check value of b"123456789" is 0xDF)."""
    crc = _INIT
    for b in data:
        crc = _TABLE[crc ^ b]
    return crc ^ _XOROUT


def _steps(x: int, times: int) -> int:
    """The byte table applied ``times`` times: a byte's share of the CRC after that many
    more bytes."""
    for _ in range(times):
        x = _TABLE[x]
    return x


# Byte k (1..7) of the payload goes through 9 − k steps (the rest of the payload and the
# data ID), the init value through all eight, the data ID through the last.
_SHARE = {k: [_steps(b, 9 - k) for b in range(256)] for k in range(1, 8)}
_W12 = [_SHARE[1][x & 0xFF] ^ _SHARE[2][x >> 8] for x in range(1 << 16)]
_W34 = [_SHARE[3][x & 0xFF] ^ _SHARE[4][x >> 8] for x in range(1 << 16)]
_W56 = [_SHARE[5][x & 0xFF] ^ _SHARE[6][x >> 8] for x in range(1 << 16)]
_W7 = _SHARE[7]
_INIT_SHARE = _steps(_INIT, 8) ^ _XOROUT


def word_crc(word: int, data_id: int) -> int:
    """The Profile 2 CRC of the 8-byte payload whose little-endian integer is ``word``
    (byte 0, where the CRC goes, is ignored)."""
    return (
        _INIT_SHARE
        ^ _TABLE[data_id]
        ^ _W12[(word >> 8) & 0xFFFF]
        ^ _W34[(word >> 24) & 0xFFFF]
        ^ _W56[(word >> 40) & 0xFFFF]
        ^ _W7[word >> 56]
    )


def profile2_crc(payload: bytes | bytearray, data_id: int) -> int:
    """The Profile 2 CRC of an 8-byte payload (its byte 0 ignored): what byte 0 must hold."""
    return word_crc(int.from_bytes(payload[:PAYLOAD_BYTES], "little"), data_id)
