"""A pair of in-process CAN buses for lockstep simulation.

python-can's ``virtual`` interface is built for threads (a locked queue per bus, a copy per
frame); a lockstep simulation runs both nodes in one thread and needs none of that.
:func:`lockstep_pair` returns two ``can.BusABC`` buses whose frames go straight into the
other's deque. Everything above the bus is unchanged: can.Message, cantools, E2E
protection, counters.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import can


class LockstepBus(can.BusABC):
    def __init__(self, channel: str = "lockstep", **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"lockstep {channel}"
        self._rx: deque[can.Message] = deque()
        self.peer: LockstepBus | None = None
        self._open = True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open or self.peer is None or not self.peer._open:
            raise can.CanOperationError("lockstep bus is closed")
        self.peer._rx.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self._rx.popleft() if self._rx else None), False

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """BusABC.recv without its clock and logging when no filters are set: in lockstep
        nothing ever waits (the other node has run before this one reads), so a read is a
        pop. With filters, BusABC.recv as it is."""
        if self._filters:
            return super().recv(0.0 if timeout is None else timeout)
        return self._rx.popleft() if self._rx else None

    def shutdown(self) -> None:
        self._open = False
        super().shutdown()


def lockstep_pair() -> tuple[LockstepBus, LockstepBus]:
    a, b = LockstepBus("a"), LockstepBus("b")
    a.peer, b.peer = b, a
    return a, b
