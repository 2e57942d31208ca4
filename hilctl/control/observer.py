"""Who watches a run: the loop hands every cycle's row, every CAN frame it sends or takes,
every FBG frame it is given and every event to a :class:`RunObserver`, passed in when the
loop is made. A run's recording (:mod:`hilctl.recording`), its CAN trace
(:mod:`hilctl.io.asc_trace`) and the daemon's view of the running insertion are observers;
:class:`Observers` hands one run to several. The loop knows nothing else of them, and
nothing reaches into the loop or its bus from outside.

Times are the run's own (``t_s``: the loop's ticks over the tick rate, in lockstep and in
real time alike). An observer must not block: it runs inside the 1 kHz cycle. One that
raises stops the run safely, with the reason (:func:`failure_reason`: a full disk, a
recorder that is gone): an insertion nobody records is not an experiment. Within
:class:`Observers` the one that raised is dropped and the others go on, so that what can
still be recorded of the stop is.
"""

from __future__ import annotations

import errno
from collections.abc import Mapping
from typing import Protocol

import can

from hilctl.core.frames import WavelengthFrame
from hilctl.errors import DiskFullError


class RunObserver(Protocol):
    def on_cycle(self, row: tuple[float, ...]) -> None:
        """A cycle's row, the columns of :data:`hilctl.control.recorder.COLUMNS` (its time
        first), once its command is sent."""

    def on_can(self, t_s: float, msg: can.Message) -> None:
        """A frame the loop sent (``msg.is_rx`` False) or took off the bus (True)."""

    def on_fbg(self, t_s: float, frame: WavelengthFrame) -> None:
        """An FBG frame the loop was given (before it is checked)."""

    def on_event(self, t_s: float, name: str, fields: Mapping[str, object]) -> None:
        """A state change, a fault, a warning (:mod:`hilctl.control.events`)."""


def failure_reason(err: BaseException, what: str) -> str:
    """The stop reason for an observer that raised ``err`` while taking ``what``: a full
    disk says so first (the operator makes room), anything else names the recording."""
    if isinstance(err, DiskFullError):
        return str(err)
    if isinstance(err, OSError) and err.errno == errno.ENOSPC:
        return f"disk full: {err.strerror} (writing the {what})"
    return f"recording failed ({what}): {type(err).__name__}: {err}"


class CycleObserver:
    """An observer of the cycles alone: the frames and events pass it by."""

    def on_cycle(self, row: tuple[float, ...]) -> None:
        raise NotImplementedError

    def on_can(self, t_s: float, msg: can.Message) -> None:
        pass

    def on_fbg(self, t_s: float, frame: WavelengthFrame) -> None:
        pass

    def on_event(self, t_s: float, name: str, fields: Mapping[str, object]) -> None:
        pass


class Observers:
    """Several observers as one, called in the order given. One that raises is dropped, the
    others are still called, and the first error is raised after them."""

    def __init__(self, *observers: RunObserver) -> None:
        self.observers = list(observers)

    def on_cycle(self, row: tuple[float, ...]) -> None:
        failed: list[tuple[RunObserver, Exception]] = []
        for o in self.observers:
            try:
                o.on_cycle(row)
            except Exception as err:
                failed.append((o, err))
        if failed:
            self._drop(failed)

    def on_can(self, t_s: float, msg: can.Message) -> None:
        failed: list[tuple[RunObserver, Exception]] = []
        for o in self.observers:
            try:
                o.on_can(t_s, msg)
            except Exception as err:
                failed.append((o, err))
        if failed:
            self._drop(failed)

    def on_fbg(self, t_s: float, frame: WavelengthFrame) -> None:
        failed: list[tuple[RunObserver, Exception]] = []
        for o in self.observers:
            try:
                o.on_fbg(t_s, frame)
            except Exception as err:
                failed.append((o, err))
        if failed:
            self._drop(failed)

    def on_event(self, t_s: float, name: str, fields: Mapping[str, object]) -> None:
        failed: list[tuple[RunObserver, Exception]] = []
        for o in self.observers:
            try:
                o.on_event(t_s, name, fields)
            except Exception as err:
                failed.append((o, err))
        if failed:
            self._drop(failed)

    def _drop(self, failed: list[tuple[RunObserver, Exception]]) -> None:
        for o, _ in failed:
            self.observers.remove(o)
        raise failed[0][1]
