"""Known-answer frames: every DBC message, its bytes written out by hand from the DBC's
layout (little-endian fields, the alive counter in byte 1's low nibble) with byte 0 the
AUTOSAR E2E Profile 2 CRC. A change to the DBC, the layout code or the CRC that changes a
byte on the wire fails here, whatever the code and cantools agree on between them."""

from __future__ import annotations

import pytest

from hilctl.io.protocol import Codec
from hilctl.io.protocol.e2e import crc8_autosar

#: (message, signals, the frame with counter 0, the frame with counter 5)
KNOWN = [
    ("EmergencyStop", {"Source": 1, "Reason": 2},
     "C5 10 02 00 00 00 00 00", "1E 15 02 00 00 00 00 00"),
    ("Sync", {"Tick": 123456},  # 0x0001E240
     "DE 00 40 E2 01 00 00 00", "05 05 40 E2 01 00 00 00"),
    ("DriveCommand", {"Enable": 1, "FaultReset": 0, "SetpointMm": -1.23456, "FrameTick": 4321},
     "92 10 C0 1D FE E1 10 00", "49 15 C0 1D FE E1 10 00"),  # -123456 in 24 bits: FE1DC0
    ("DriveStatus", {"State": 1, "Faults": 0, "ForceN": -2.5, "PositionMm": 3.14159},
     "C0 10 00 3C F6 2F CB 04", "1B 15 00 3C F6 2F CB 04"),  # -2500: F63C; 314159: 04CB2F
    ("StageCommand", {"Enable": 1, "Reset": 0, "SpeedMmS": 5.0, "TargetDepthMm": 80.0},
     "89 10 88 13 00 12 7A 00", "52 15 88 13 00 12 7A 00"),  # 5000: 1388; 8000000: 7A1200
    ("StageStatus", {"State": 1, "DepthMm": 12.34567, "SpeedMmS": 5.0},
     "B3 10 87 D6 12 88 13 00", "68 15 87 D6 12 88 13 00"),  # 1234567: 12D687
    ("HeartbeatHilctl", {"State": 2},
     "BC 20 00 00 00 00 00 00", "67 25 00 00 00 00 00 00"),
    ("HeartbeatFwsim", {"State": 1},
     "37 10 00 00 00 00 00 00", "EC 15 00 00 00 00 00 00"),
    ("EndEffectorIdentity", {"Reason": 1, "ProtocolVersion": 1, "DbcCrc32": 0xDEADBEEF,
                             "BootId": 42},
     "68 10 01 EF BE AD DE 2A", "B3 15 01 EF BE AD DE 2A"),  # the CRC-32 little-endian
    ("IdentityRequest", {},
     "B8 00 00 00 00 00 00 00", "63 05 00 00 00 00 00 00"),
]  # fmt: skip


def test_every_message_of_the_dbc_has_a_known_frame() -> None:
    assert {k[0] for k in KNOWN} == {m.name for m in Codec.load().db.messages}


def test_the_crc_is_crc8_autosar_with_its_check_value() -> None:
    assert crc8_autosar(b"123456789") == 0xDF


@pytest.mark.parametrize("case", KNOWN, ids=[k[0] for k in KNOWN])
def test_the_codec_sends_the_known_bytes(case: tuple[str, dict[str, float], str, str]) -> None:
    name, signals, first, sixth = case
    codec = Codec.load()
    frames = [codec.encode(name, signals) for _ in range(6)]
    assert bytes(frames[0].data).hex(" ").upper() == first
    assert bytes(frames[5].data).hex(" ").upper() == sixth


@pytest.mark.parametrize("case", KNOWN, ids=[k[0] for k in KNOWN])
def test_the_codec_reads_the_known_bytes_and_refuses_one_bit_flipped(
    case: tuple[str, dict[str, float], str, str],
) -> None:
    name, signals, first, _ = case
    frame = Codec.load().encode(name, signals)
    frame.data = bytearray(bytes.fromhex(first))
    receiver = Codec.load()
    got = receiver.receive(frame)
    assert got is not None
    assert got[0] == name and got[1]["Counter"] == 0
    for key, value in signals.items():
        assert got[1][key] == pytest.approx(value, abs=1e-9), key
    frame.data[3] ^= 0x01  # a bit flipped on the wire (a fresh receiver: no counter check)
    fresh = Codec.load()
    assert fresh.receive(frame) is None and fresh.counters.bad_crc == 1
