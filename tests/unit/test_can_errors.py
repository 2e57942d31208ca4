"""Error frames name their trouble (linux/can/error.h), so that a stop reads "bus-off" or
"error passive" rather than a class number."""

from __future__ import annotations

import can
import pytest

from hilctl.io.can_errors import describe


def _error(cls: int, state: int = 0) -> can.Message:
    return can.Message(
        arbitration_id=cls, is_error_frame=True, data=bytes([0, state, 0, 0, 0, 0, 0, 0])
    )


@pytest.mark.parametrize(
    ("cls", "state", "words"),
    [
        (0x40, 0, "bus-off"),
        (0x04 | 0x40, 0x20, "bus-off"),  # passive on the way to bus-off: the graver
        (0x04, 0x10, "error passive"),
        (0x04, 0x20, "error passive"),
        (0x04, 0x08, "error warning"),
        (0x20, 0, "no acknowledge"),
        (0x01, 0, "transmit timeout"),
        (0x08 | 0x80, 0, "protocol violation"),
        (0x04, 0x00, "class 0x00000004"),  # a controller frame that says no state
        (0x200, 0, "class 0x00000200"),
    ],
)
def test_the_error_class_is_named(cls: int, state: int, words: str) -> None:
    assert describe(_error(cls, state)) == words


def test_a_short_error_frame_is_still_named() -> None:
    assert describe(can.Message(arbitration_id=0x04, is_error_frame=True, data=b"")) == (
        "class 0x00000004"
    )
