"""The CAN protocol of the DBC (:mod:`hilctl.dbc`): its states, its E2E protection, each
message's precompiled frame path, and the codec that encodes and supervises frames.

- :mod:`.states`: the enums of the DBC's state and fault signals;
- :mod:`.e2e`: AUTOSAR E2E Profile 2 (the CRC-8 and the alive counter);
- :mod:`.layout`: a message's bit layout as straight-line code;
- :mod:`.frames`: one message's whole frame path compiled;
- :mod:`.codec`: :class:`Codec`, encode and supervised receive.
"""

from hilctl.io.protocol.codec import Codec, RxCounters
from hilctl.io.protocol.e2e import DATA_IDS, profile2_crc
from hilctl.io.protocol.states import (
    DriveFault,
    DriveState,
    EstopReason,
    HeartbeatState,
    IdentityReason,
)

__all__ = [
    "DATA_IDS",
    "Codec",
    "DriveFault",
    "DriveState",
    "EstopReason",
    "HeartbeatState",
    "IdentityReason",
    "RxCounters",
    "profile2_crc",
]
