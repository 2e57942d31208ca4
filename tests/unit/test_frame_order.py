"""The FBG frames' order (hilctl/core/frame_order.py): a wrap of the u32 sequence is no
fault, a frame out of order is one, and the frames missing between two are counted."""

from __future__ import annotations

from hilctl.core.frame_order import SEQUENCE_MODULUS, FrameOrder

MS = 1_000_000


def _feed(frames: list[tuple[int, int]]) -> tuple[FrameOrder, list[str]]:
    order = FrameOrder()
    return order, [order.check(seq, t) for seq, t in frames]


def test_a_sequence_that_wraps_is_in_order() -> None:
    top = SEQUENCE_MODULUS - 2
    order, said = _feed([(top, 0), (top + 1, MS), (0, 2 * MS), (1, 3 * MS)])
    assert said == ["", "", "", ""] and order.faults == 0 and order.lost == 0


def test_frames_missing_across_a_wrap_are_lost_not_faults() -> None:
    order, said = _feed([(SEQUENCE_MODULUS - 1, 0), (2, 4 * MS)])
    assert said == ["", ""] and order.lost == 2


def test_a_repeated_or_earlier_frame_is_a_fault() -> None:
    order, said = _feed([(10, 0), (10, MS), (7, 2 * MS), (8, 3 * MS)])
    assert said[1] == "sequence 10 repeated"
    assert said[2] == "sequence went back, 10 → 7"
    assert said[3] == "" and order.faults == 2


def test_a_clock_that_goes_back_or_leaps_is_a_fault() -> None:
    order, said = _feed([(1, 5000 * MS), (2, 4000 * MS), (3, 4001 * MS), (4, 9000 * MS)])
    assert said == ["", "timestamp went back 1000.000 ms", "", "timestamp jumped 4.999 s ahead"]
    assert order.faults == 2
