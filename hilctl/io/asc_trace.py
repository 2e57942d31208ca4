"""A run's CAN trace as an ASC file (``can.asc``): python-can's :class:`can.ASCWriter`, its
lines made in batches.

``ASCWriter.on_message_received`` formats each frame through two ``str.format`` calls and
writes it, and a lockstep insertion has tens of thousands of frames: a large share of a
session run's time. :class:`AscTrace` is an ``ASCWriter`` that keeps a classical data frame
until :data:`BATCH_FRAMES` have come and then writes their lines at once, each line made of
the same two templates (``FORMAT_EVENT``, ``FORMAT_MESSAGE``) with what they share looked up
once: the text of a frame's channel, ID, direction and DLC, and of its time. Anything else (the
first frame, which writes the header; error, remote and FD frames; a frame without a time)
flushes the batch and goes through ``ASCWriter`` as it is, so the file is the one
``ASCWriter`` writes, byte for byte (tests/codec/test_asc_trace.py holds the two equal on
arbitrary frames; python-can stays the reference). If python-can's templates ever change
shape, every frame takes ``ASCWriter``'s own path.

What a crash of the run's process loses: the frames of the batch not yet written, at most
:data:`BATCH_FRAMES`, besides what the file's buffer held (ASCWriter's too).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import can
from can.util import channel2int

#: Frames held before their lines are written: 16 lockstep ticks of four frames, a few tens
#: of ms of a real-time run, whose trace is written on the loop's thread. Larger batches
#: save little a frame and make the one cycle that writes them long.
BATCH_FRAMES = 64


class AscTrace(can.ASCWriter):
    """``can.ASCWriter(path)`` with its lines made in batches (see the module doc). A
    python-can Listener; :meth:`stop` writes what is held and closes the file."""

    def __init__(self, file: Any, channel: int = 1, **kwargs: Any) -> None:
        super().__init__(file, channel=channel, **kwargs)
        self._held: list[can.Message] = []
        #: (channel, ID, extended, Rx, DLC) → the line's middle: "1  100  …  Tx   d 8 ".
        self._heads: dict[tuple[Any, int, bool, bool, int], str] = {}
        self._batched = self.FORMAT_EVENT.endswith("{message}\n") and self.FORMAT_MESSAGE.endswith(
            " {data}"
        )

    def on_message_received(self, msg: can.Message) -> None:
        if (
            self._batched
            and self.header_written
            and msg.timestamp is not None
            and not (msg.is_error_frame or msg.is_remote_frame or msg.is_fd)
        ):
            held = self._held
            held.append(msg)
            if len(held) >= BATCH_FRAMES:
                self.flush_held()
            return
        self.flush_held()  # what came before goes first
        super().on_message_received(msg)

    def flush_held(self) -> None:
        """Write the lines of the frames held (in the order they came)."""
        held = self._held
        if not held:
            return
        heads, started, event = self._heads, self.started, self.FORMAT_EVENT
        lines = []
        last_t: float | None = None
        stamp = ""
        for msg in held:
            key = (msg.channel, msg.arbitration_id, msg.is_extended_id, msg.is_rx, msg.dlc)
            head = heads.get(key)
            if head is None:
                head = heads[key] = self._head(msg)
            t = msg.timestamp
            if t != last_t:  # ASCWriter.log_event's relative time, one text per time
                last_t = t
                # event.format(message="") is the line up to its message: the time's text
                stamp = event.format(timestamp=t - started if t >= started else t, message="")
                stamp = stamp[:-1]
            lines.append(f"{stamp}{head}{msg.data.hex(' ').upper()}\n")
        held.clear()
        self.file.write("".join(lines))

    def _head(self, msg: can.Message) -> str:
        """A classical data frame's line between its time and its data, as
        ``ASCWriter.on_message_received`` makes it (its data left empty)."""
        channel = channel2int(msg.channel)
        channel = self.channel if channel is None else channel + 1
        arb_id = f"{msg.arbitration_id:X}" + ("x" if msg.is_extended_id else "")
        text: str = self.FORMAT_MESSAGE.format(
            channel=channel,
            id=arb_id,
            dir="Rx" if msg.is_rx else "Tx",
            dtype=f"d {msg.dlc:x}",
            data="",
        )
        return text

    def stop(self) -> None:
        if not self.file.closed:
            self.flush_held()
        super().stop()


class CanTrace:
    """A run's CAN trace as a run observer (:class:`hilctl.control.observer.RunObserver`):
    every frame the loop sends or takes, to a python-can Listener (an :class:`AscTrace`, a
    ``can.Printer``...). Stamped with the run's time in lockstep (``run_time``), else with
    the bus's receive time, or the wall clock for a frame the loop sent."""

    def __init__(self, listener: can.Listener, run_time: bool) -> None:
        self.listener, self.run_time = listener, run_time

    def on_can(self, t_s: float, msg: can.Message) -> None:
        if self.run_time:
            msg.timestamp = t_s
        elif not msg.timestamp:
            msg.timestamp = time.time()
        self.listener.on_message_received(msg)

    def on_cycle(self, row: tuple[float, ...]) -> None:
        pass

    def on_fbg(self, t_s: float, frame: Any) -> None:
        pass

    def on_event(self, t_s: float, name: str, fields: Mapping[str, object]) -> None:
        pass
