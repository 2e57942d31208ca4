"""The batched ASC trace (hilctl.io.asc_trace) writes the file python-can's ASCWriter writes.

python-can is the reference: the same frames through both writers give the same file, line
for line, except the first (the date the file was opened). The frames are arbitrary: standard
and extended IDs, any DLC and payload, either direction, channels as python-can's interfaces
give them, times that go back, and error, remote and FD frames in between (which take
ASCWriter's own path and must not be written out of order)."""

from __future__ import annotations

from pathlib import Path

import can
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hilctl.io import asc_trace
from hilctl.io.asc_trace import AscTrace


@st.composite
def frames(draw: st.DrawFn) -> can.Message:
    kind = draw(st.sampled_from(["data"] * 6 + ["error", "remote", "fd"]))
    extended = draw(st.booleans())
    fd = kind == "fd"
    size = draw(
        st.sampled_from([0, 8, 12, 16, 20, 24, 32, 48, 64])
        if fd
        else st.just(8) | st.integers(0, 8)
    )
    return can.Message(
        timestamp=draw(st.floats(0.0, 1e5, allow_nan=False)),
        # Mostly a few IDs, as on a bus, so that frames share an ID in other directions,
        # channels and lengths.
        arbitration_id=draw(
            st.sampled_from([0x80, 0x100, 0x110])
            | st.integers(0, 0x1FFFFFFF if extended else 0x7FF)
        ),
        is_extended_id=extended,
        is_remote_frame=kind == "remote",
        is_error_frame=kind == "error",
        is_fd=fd,
        bitrate_switch=fd and draw(st.booleans()),
        dlc=size,
        data=b"" if kind == "remote" else draw(st.binary(min_size=size, max_size=size)),
        is_rx=draw(st.booleans()),
        channel=draw(st.none() | st.sampled_from([None, 0, 3, "vcan0", "can1", "ff11::1"])),
        check=False,
    )


def _both(tmp: Path, msgs: list[can.Message], batch: int) -> tuple[list[str], list[str]]:
    ref_path, ours_path = tmp / "ref.asc", tmp / "ours.asc"
    ref, ours = can.ASCWriter(str(ref_path)), AscTrace(str(ours_path))
    old = asc_trace.BATCH_FRAMES
    asc_trace.BATCH_FRAMES = batch
    try:
        for msg in msgs:
            ref.on_message_received(msg)
            ours.on_message_received(msg)
    finally:
        asc_trace.BATCH_FRAMES = old
        ref.stop()
        ours.stop()
    return (
        ref_path.read_text(encoding="utf-8").splitlines()[1:],
        ours_path.read_text(encoding="utf-8").splitlines()[1:],
    )


@settings(max_examples=150, deadline=None)
@given(msgs=st.lists(frames(), max_size=40), batch=st.integers(1, 9))
@example(  # times that go back before the first frame's: ASCWriter then writes them as is
    msgs=[
        can.Message(timestamp=5.0, arbitration_id=0x100, data=b"\x01"),
        can.Message(timestamp=2.5, arbitration_id=0x100, data=b"\x02"),
        can.Message(timestamp=7.25, arbitration_id=0x100, data=b""),
    ],
    batch=8,
)
@example(  # one ID in both directions, and as a standard and an extended ID
    msgs=[
        can.Message(timestamp=0.0, arbitration_id=0x100, data=b"\x01", is_extended_id=False),
        can.Message(timestamp=0.0, arbitration_id=0x100, data=b"\x02", is_extended_id=False),
        can.Message(
            timestamp=0.0, arbitration_id=0x100, data=b"\x03", is_extended_id=False, is_rx=True
        ),
        can.Message(timestamp=0.0, arbitration_id=0x100, data=b"\x04", is_extended_id=True),
        can.Message(
            timestamp=0.0, arbitration_id=0x100, data=b"\x05", is_extended_id=False, channel="can1"
        ),
    ],
    batch=8,
)
def test_the_batched_trace_is_the_file_python_can_writes(
    tmp_path_factory: object, msgs: list[can.Message], batch: int
) -> None:
    tmp = tmp_path_factory.mktemp("asc")  # type: ignore[attr-defined]
    ref, ours = _both(tmp, msgs, batch)
    assert ours == ref


def test_frames_are_held_for_a_batch_and_then_written(tmp_path: Path) -> None:
    """The point of the class: a data frame is not formatted when it comes; the held ones
    are written when the batch is full, in order, and read back by python-can."""
    path = tmp_path / "can.asc"
    trace = AscTrace(str(path))
    first = can.Message(timestamp=10.0, arbitration_id=0x80, data=b"\x00")
    trace.on_message_received(first)  # the header and the first line: ASCWriter's own
    msgs = [
        can.Message(
            timestamp=10.0 + k / 1000, arbitration_id=0x100 + k % 3, data=bytes([k % 256] * 8)
        )
        for k in range(asc_trace.BATCH_FRAMES + 5)
    ]
    for msg in msgs[: asc_trace.BATCH_FRAMES - 1]:
        trace.on_message_received(msg)
    assert len(trace._held) == asc_trace.BATCH_FRAMES - 1
    for msg in msgs[asc_trace.BATCH_FRAMES - 1 :]:
        trace.on_message_received(msg)
    assert len(trace._held) == 5  # a full batch went out
    trace.stop()
    back = list(can.ASCReader(str(path)))
    assert [m.arbitration_id for m in back] == [0x80] + [m.arbitration_id for m in msgs]
    assert [bytes(m.data) for m in back[1:]] == [bytes(m.data) for m in msgs]
    assert back[-1].timestamp - back[0].timestamp == pytest.approx((len(msgs) - 1) / 1000)


def test_an_error_frame_is_written_after_the_frames_held_before_it(tmp_path: Path) -> None:
    path = tmp_path / "can.asc"
    trace = AscTrace(str(path))
    for k in range(4):
        trace.on_message_received(
            can.Message(timestamp=k * 1e-3, arbitration_id=0x110, data=bytes([k]))
        )
    trace.on_message_received(can.Message(timestamp=5e-3, is_error_frame=True))
    trace.stop()
    lines = path.read_text(encoding="utf-8").splitlines()
    body = [ln for ln in lines if "110" in ln or "ErrorFrame" in ln]
    assert [ln.split()[-1] for ln in body] == ["00", "01", "02", "03", "ErrorFrame"]


def test_templates_of_another_shape_take_ascwriters_own_path(tmp_path: Path) -> None:
    """A python-can whose line templates end otherwise (here: a trailing comment): nothing
    is batched, and the file is still the one ASCWriter writes."""
    event = "{timestamp: 9.6f} {message} // hilctl\n"

    class Ref(can.ASCWriter):
        FORMAT_EVENT = event

    class Ours(AscTrace):
        FORMAT_EVENT = event

    msgs = [
        can.Message(timestamp=k * 1e-3, arbitration_id=0x100, data=bytes([k]), is_extended_id=False)
        for k in range(5)
    ]
    ref, ours = Ref(str(tmp_path / "ref.asc")), Ours(str(tmp_path / "ours.asc"))
    for msg in msgs:
        ref.on_message_received(msg)
        ours.on_message_received(msg)
        assert not ours._held
    ref.stop()
    ours.stop()
    lines = (tmp_path / "ours.asc").read_text(encoding="utf-8").splitlines()
    assert lines[1:] == (tmp_path / "ref.asc").read_text(encoding="utf-8").splitlines()[1:]
    assert sum("// hilctl" in ln for ln in lines) == len(msgs) + 1  # and "Start of measurement"
