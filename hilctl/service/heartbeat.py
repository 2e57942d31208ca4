"""hilctl's CAN heartbeat (CiA 301 producer): ``HeartbeatHilctl`` every ``[can]
heartbeat_period_ms``, from a thread of its own.

The end effector consumes it (firmware_sim/node.py): from the first heartbeat heard, silence
for its heartbeat timeout latches HEARTBEAT_LOST, so a controller that dies while nothing
moves still leaves the rig in a state that needs the operator. A thread, because the daemon's
main thread blocks for seconds at times (a session's plan, a lockstep session) and a heartbeat
says "this process is alive", not "this loop is on time": the control loop's own timeliness
is watched by the end effector's command timeout and by systemd's watchdog. The thread runs
at a real-time priority above the loop's (:mod:`hilctl.service.privileges`), so that no work
of the daemon's can starve it. :meth:`close`
sends a last heartbeat with State STOPPED, which ends the monitoring on a clean exit.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import can

from hilctl.io.protocol import Codec, HeartbeatState
from hilctl.service.privileges import raise_this_thread


class HeartbeatProducer:
    """Send ``state()`` as HeartbeatHilctl every ``period_s`` on ``bus`` (:meth:`start`)."""

    def __init__(
        self,
        bus: can.BusABC,
        codec: Codec,
        period_s: float,
        state: Callable[[], HeartbeatState],
        priority: int = 0,
    ) -> None:
        self.bus, self.codec, self.period_s, self.state = bus, codec, period_s, state
        #: SCHED_FIFO priority of the thread (0: none), and what the thread got.
        self.priority = priority
        self.sched = ""
        self.sent = 0
        self.failed = 0  # sends the bus refused (it is down: the end effector will notice)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="hilctl-heartbeat", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        self.sched = raise_this_thread(self.priority)
        while not self._stop.wait(self.period_s):
            self._send(self.state())

    def _send(self, state: HeartbeatState) -> None:
        try:
            self.bus.send(self.codec.encode("HeartbeatHilctl", {"State": int(state)}))
            self.sent += 1
        except (can.CanError, OSError, ValueError):
            self.failed += 1

    def close(self) -> None:
        """Stop, then one heartbeat STOPPED (a clean exit). Idempotent."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._thread = None
        self._send(HeartbeatState.STOPPED)
