"""The recorder process of one owner (a session's worker, the daemon, a bench), and the
orders its owner sends it.

``python -m hilctl.recording`` (:mod:`.writer`) is started as a plain child process, its
orders on a socket pair (a :class:`multiprocessing.connection.Connection` over it): no
multiprocessing start method, no helper processes, safe to start from the daemon, which has
threads. It ends on :meth:`RecorderProcess.close`, or by itself when its owner is gone (the
socket closes), after finishing every file it has open. The owner makes one and passes it
to every run it records (:meth:`hilctl.recording.Recording.start`).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from hilctl.recording.rings import Sizes

#: How long the recorder may take to take a run (s; its first start imports foxglove).
START_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class RunStart:
    """The order that opens a run's file: where it goes, where its columns are, what it
    attaches."""

    run: str  # the run's label (its directory's name)
    path: str  # where run.mcap goes
    rings_path: str
    sizes: Sizes
    fbg_shape: tuple[int, int]
    guide_to_tissue_mm: float
    t0_ns: int  # wall-clock time of the run's t = 0 (the messages' log times)
    attachments: dict[str, tuple[str, bytes]]  # name → (media type, data)
    metadata: dict[str, dict[str, str]]
    #: While the run goes on, nothing is written while the free space where the file is
    #: lies under this: the run's columns hold it, and the run stops on the full disk
    #: itself. At the run's end the rest is written while :data:`FINAL_ROOM_BYTES` are
    #: free (the session gives up its reserve first), then the file is closed whole: a
    #: write that fails leaves an MCAP file without its summary (the seeking reader refuses
    #: it), and no later close can mend that.
    stop_below_bytes: int = 0


#: The room a file's last chunk and its summary need (bytes).
FINAL_ROOM_BYTES = 1 << 20


class RecorderProcess:
    """``python -m hilctl.recording``, serving the live view too when ``live`` gives its
    address (``{"host", "port", "rate_hz"}``). A context manager: leaving it finishes every
    file and ends the process."""

    def __init__(self, live: dict[str, Any] | None = None) -> None:
        ours, theirs = socket.socketpair()
        cmd = [sys.executable, "-m", "hilctl.recording", str(theirs.fileno())]
        if live:
            cmd.append(json.dumps(live))
        self.proc = subprocess.Popen(cmd, pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL)
        # SCHED_IDLE from its first instruction on, not from when its own main() says so: a
        # SCHED_FIFO daemon's child inherits SCHED_FIFO, and its imports (numpy, cantools,
        # foxglove) would hold a core from firmware_sim and the end effector's watchdog.
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(self.proc.pid, os.SCHED_IDLE, os.sched_param(0))
        theirs.close()
        # Our end never blocks: a recorder that stops reading makes a send fail (the run is
        # told), it cannot hold up the loop that sends an event.
        ours.setblocking(False)
        self.conn = Connection(ours.detach())
        self.live_port: int | None = None
        self.error = ""
        #: What the process said of each run: why it stopped writing its file, and whether
        #: it closed it whole (and a note if not).
        self.failed: dict[str, str] = {}
        self.closed: dict[str, tuple[bool, str]] = {}
        self._synced = 0
        self._gone = False  # the connection has reached its end
        if live:
            reply = self._reply(START_TIMEOUT_S)
            if reply is not None and reply[0] == "live":
                self.live_port = int(reply[1])
            elif reply is not None:
                self.error = str(reply[1])

    def __enter__(self) -> RecorderProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _reply(self, timeout_s: float) -> tuple[Any, ...] | None:
        """The next message from the process within ``timeout_s`` (None, and ``error``
        set, if none came); a note of a run's file is filed on the way."""
        try:
            if self.conn.poll(timeout_s):
                reply: tuple[Any, ...] = self.conn.recv()
                if reply[0] == "failed":
                    self.failed[reply[1]] = str(reply[2])
                elif reply[0] == "closed":
                    self.closed[reply[1]] = (bool(reply[2]), str(reply[3]))
                elif reply[0] == "synced":
                    self._synced += 1
                return reply
        except (EOFError, OSError):
            self._gone = True  # the other end has closed: nothing more will come
        self.error = (
            f"the recorder process did not answer within {timeout_s:g} s"
            if self.alive
            else "the recorder process is gone"
        )
        return None

    def failure(self, run: str) -> str:
        """Why the process stopped writing ``run``'s file ("" if it has not), reading what
        it has said without waiting; a process that is gone says so."""
        while not self._gone and self._poll_now():
            self._reply(0.0)
        if run in self.failed:
            return self.failed[run]
        return "" if self.alive else "the recorder process is gone"

    def _poll_now(self) -> bool:
        try:
            return not self.conn.closed and self.conn.poll(0.0)
        except (EOFError, OSError):
            return False

    def wait_closed(self, run: str, timeout_s: float) -> tuple[bool, str]:
        """Wait until the process says it has closed ``run``'s file: (whole, note)."""
        deadline = time.monotonic() + timeout_s
        while run not in self.closed:
            left = deadline - time.monotonic()
            if self._gone or left <= 0 or self._reply(left) is None:
                return False, self.failed.get(run) or self.error
        return self.closed.pop(run)

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def send(self, message: tuple[Any, ...]) -> bool:
        """Hand a message over; False (and :attr:`error` set) if the process is gone."""
        try:
            self.conn.send(message)
            return True
        except (OSError, ValueError) as err:
            self.error = f"the recorder process takes no more messages ({err})"
            return False

    def sync(self, timeout_s: float = 30.0) -> bool:
        """Wait until it has carried out every order sent so far (every run that has
        ended has its file finished); False if it is gone or did not answer in time."""
        if not self.send(("sync",)):
            return False
        wanted = self._synced + 1
        deadline = time.monotonic() + timeout_s
        while self._synced < wanted:
            left = deadline - time.monotonic()
            if self._gone or left <= 0 or self._reply(left) is None:
                return False
        return True

    def close(self, timeout_s: float = 30.0) -> None:
        """Let it finish every open file, then end it. Idempotent."""
        if not self.conn.closed:
            self.send(("stop",))
            self.conn.close()
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5.0)
