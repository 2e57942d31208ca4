"""Who watches a run: the loop hands every cycle's row, every CAN frame it sends or takes,
every FBG frame it is given and every event to a :class:`RunObserver`, passed in when the
loop is made. A run's recording (:mod:`hilctl.recording`), its CAN trace
(:mod:`hilctl.io.asc_trace`) and the daemon's view of the running insertion are observers;
:class:`Observers` hands one run to several. The loop knows nothing else of them, and
nothing reaches into the loop or its bus from outside.

Times are the run's own (``t_s``: the loop's ticks over the tick rate, in lockstep and in
real time alike). An observer must not block: it runs inside the 1 kHz cycle. One that
raises is dropped for the rest of the run and the loop says so (an ``internal_error``
event); the run goes on.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

import can

from hilctl.core.frames import WavelengthFrame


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


class Observers:
    """Several observers as one, called in the order given."""

    def __init__(self, *observers: RunObserver) -> None:
        self.observers = observers

    def on_cycle(self, row: tuple[float, ...]) -> None:
        for o in self.observers:
            o.on_cycle(row)

    def on_can(self, t_s: float, msg: can.Message) -> None:
        for o in self.observers:
            o.on_can(t_s, msg)

    def on_fbg(self, t_s: float, frame: WavelengthFrame) -> None:
        for o in self.observers:
            o.on_fbg(t_s, frame)

    def on_event(self, t_s: float, name: str, fields: Mapping[str, object]) -> None:
        for o in self.observers:
            o.on_event(t_s, name, fields)
