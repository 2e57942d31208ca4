"""Each run recorded as one MCAP file, ``run.mcap``, and the daemon's live view.

The run's process does as little as it can: the loop's rows, CAN frames and FBG frames go
into shared columns (:mod:`.rings`: stores and a count, no serialisation), events into a
pipe. A recorder process (:mod:`.writer`, one per owner: a session's worker, the daemon)
reads them and writes the MCAP through foxglove-sdk, whose one ``log()`` path also feeds
the Foxglove WebSocket server of ``[live]``.

::

    recording = Recording.start(recorder(), run_dir, cfg, plan, metadata)
    recording.attach(loop)                # when the loop exists (keep["attach"])
    ...                                   # the run; recording.can(msg) from the CAN trace
    recording.close()                     # after cycles.csv is written

A recording never stops a run: if the recorder process is gone, the run goes on and the
recording says so in the run's meta.json (``recording`` key).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing.util
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.io.lockstep_bus import LockstepBus
from hilctl.recording.rings import Rings, Sizes, TakenFrames
from hilctl.recording.writer import RunStart

#: How long the recorder may take to take a run (s; its first start imports foxglove).
START_TIMEOUT_S = 30.0
#: The run hands its frames over in batches of at most this many cycles, and of no more
#: than about this much wall time (s): the batch's size follows the cycles' rate (~20 at
#: 1 kHz, the live view's period). What a crash of the run's own process loses, besides the
#: recorder's last chunk.
BATCH_CYCLES = 128
BATCH_S = 0.02
#: A run on the lockstep buses (both nodes in this process, faster than real time) whose
#: recorder serves no live view (a session's worker's; the daemon's does, even for a
#: lockstep session) hands them over every this many cycles instead: ~60 ms of its wall
#: time here, well inside the recorder's chunk (``writer.FLUSH_S``), which bounds what a
#: crash loses anyway. In a profile, batches of 512 cycles take ~0.4 points of a lockstep
#: run less than batches of 128 (``tools/recording_share.py``: publish_cycles 1.9 → 1.5 %
#: of the run); in wall time the two were not told apart (docs/performance.md, 2026-12-18).
LOCKSTEP_BATCH_CYCLES = 512


class RecorderProcess:
    """The recorder process of one owner: ``python -m hilctl.recording``, its orders
    on a socket pair (a :class:`multiprocessing.connection.Connection` over it). A plain
    child process: no multiprocessing start method, no helper processes, safe to start from
    the daemon, which has threads. It ends on :meth:`close`, or by itself when its owner is
    gone (the socket closes), after finishing every file it has open."""

    def __init__(self, live: dict[str, Any] | None = None) -> None:
        ours, theirs = socket.socketpair()
        cmd = [sys.executable, "-m", "hilctl.recording", str(theirs.fileno())]
        if live:
            cmd.append(json.dumps(live))
        self.proc = subprocess.Popen(cmd, pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL)
        # SCHED_IDLE from its first instruction on, not from when its own main() says so: a
        # SCHED_FIFO daemon's child inherits SCHED_FIFO, and its imports (numpy, cantools,
        # foxglove: ~1 s here) would hold a core from firmware_sim and the end effector's
        # 20 ms watchdog (a run stopped at 0.1 mm in CI, 2026-12-17).
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(self.proc.pid, os.SCHED_IDLE, os.sched_param(0))
        theirs.close()
        # Our end never blocks: a recorder that stops reading makes a send fail (the run is
        # told, and goes on), it cannot hold up the loop that sends an event.
        ours.setblocking(False)
        self.conn = Connection(ours.detach())
        self.live_port: int | None = None
        self.error = ""
        if live:
            reply = self._reply(START_TIMEOUT_S)
            if reply is not None and reply[0] == "live":
                self.live_port = int(reply[1])
            elif reply is not None:
                self.error = str(reply[1])

    def _reply(self, timeout_s: float) -> tuple[Any, ...] | None:
        try:
            if self.conn.poll(timeout_s):
                reply: tuple[Any, ...] = self.conn.recv()
                return reply
        except (EOFError, OSError):
            pass
        self.error = (
            f"the recorder process did not answer within {timeout_s:g} s"
            if self.alive
            else "the recorder process is gone"
        )
        return None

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
        reply = self._reply(timeout_s)
        return reply is not None and reply[0] == "synced"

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


_PROCESS: RecorderProcess | None = None
_GIVEN = False  # _PROCESS came from use(): its owner closes it


def recorder() -> RecorderProcess:
    """This process's recorder (a session's worker records all its runs through one),
    started on first use and again if it has died. It is closed when this process exits
    (a multiprocessing finaliser: it runs in a pool's worker too, before the worker's
    daemonic children are ended), so that every file it has open is finished."""
    global _PROCESS, _GIVEN
    if _PROCESS is None or not _PROCESS.alive:
        _PROCESS, _GIVEN = RecorderProcess(), False
        multiprocessing.util.Finalize(_PROCESS, _PROCESS.close, exitpriority=10)
    return _PROCESS


def close_recorder() -> None:
    """End this process's recorder (its files finished), unless its owner gave it
    (:func:`use`: the daemon's lives as long as the daemon)."""
    global _PROCESS
    if _PROCESS is not None and not _GIVEN:
        _PROCESS.close()
        _PROCESS = None


def use(process: RecorderProcess | None) -> None:
    """Record this process's runs through ``process`` (the daemon's, which serves the live
    view), until ``use(None)``."""
    global _PROCESS, _GIVEN
    _PROCESS, _GIVEN = process, process is not None


class _NoLoop:
    ticks = 0  # before the loop is attached: time 0


class Recording:
    """One run's recording: its shared columns and the taps the run calls."""

    def __init__(self, process: RecorderProcess, rings: Rings, run: str, path: Path) -> None:
        self.process, self.rings, self.run, self.path = process, rings, run, path
        self.clock: Callable[[], float] = lambda: 0.0
        self._loop: Any = _NoLoop()
        self._period = 1.0
        # The frames since the last batch, taken as they passed (their IDs, payloads and
        # lengths, no frame object held): the lockstep buses fill these inline
        # (LockstepBus.tap), the rest through can().
        self.sent = TakenFrames()
        self.received = TakenFrames()
        self._frames: list[Any] = []  # the FBG frames since the last batch, held (one a cycle)
        # The cycles since the last batch: how many frames of each list had come by each,
        # three ints a cycle in one flat list. No tuple a cycle: what a batch holds that the
        # garbage collector tracks (the FBG frames) stays under its threshold, so that it
        # does not run once a batch (it did: ~4 ms of a lockstep insertion).
        self._marks: list[int] = []
        self._flush_at = 1  # the row count that ends this batch
        # The loop's bus a LockstepBus and no live view: batches of LOCKSTEP_BATCH_CYCLES.
        self._lockstep = False
        self._batch_started = time.monotonic()
        self._recorder: Any = None
        self.note = ""  # why the recording is not whole ("" if it is)

    @classmethod
    def start(
        cls,
        process: RecorderProcess,
        run_dir: Path,
        cfg: Any,
        plan: Any,
        metadata: dict[str, str],
    ) -> Recording:
        """Columns for the run's worst case, and the recorder told of them."""
        from hilctl.dbc import dbc_text

        rate = cfg.drive.tick_hz
        cycles = int(cfg.insertion.depth_mm / cfg.insertion.speed_mm_s * rate * 1.5) + 1000
        layout = cfg.fbg.layout()
        fibres, gratings = layout.shape
        sizes = Sizes(cycles, len(_columns()), cycles * 4, cycles * 2, fibres * gratings)
        rings = Rings(sizes)
        path = run_dir / "run.mcap"
        from firmware_sim.config import resolved_dump

        attachments = {
            "hilctl.dbc": ("text/plain", dbc_text().encode()),
            "config.json": ("application/json", json.dumps(resolved_dump(cfg)).encode()),
            "plan.json": ("application/json", json.dumps(plan.as_dict()).encode()),
            "fbg_calibration.json": (
                "application/json",
                json.dumps(
                    {
                        "center_wavelengths_nm": cfg.fbg.center_wavelengths_nm,
                        "calibration_per_mm": cfg.fbg.calibration_per_mm,
                        "band_nm": cfg.fbg.band_nm,
                    }
                ).encode(),
            ),
        }
        start = RunStart(
            run_dir.name, str(path), rings.path, sizes, (fibres, gratings),
            cfg.geometry.guide_to_tissue_mm, time.time_ns(), attachments,
            {"hilctl": metadata},
        )  # fmt: skip
        out = cls(process, rings, run_dir.name, path)
        if not process.send(("start", start)):
            out.note = process.error
        return out

    def attach(self, loop: Any) -> None:
        """Record ``loop``: its rows, the FBG frames it is given, its events; times are the
        loop's ticks (run time, in lockstep and in real time alike)."""
        self._loop, self._period = loop, 1.0 / float(loop.cfg.drive.tick_hz)
        # A viewer sees a batch's cycles at once: the live view keeps the 20 ms batches.
        self._lockstep = isinstance(loop.bus, LockstepBus) and self.process.live_port is None
        self.clock = lambda: loop.ticks * self._period
        self._recorder = loop.recorder
        loop.recorder.share(self)
        loop.fbg_tap = self._frames.append
        loop.events.tap = self.event

    # ------------------------------------------------------------------ taps (the run's path)
    def can(self, msg: Any) -> None:
        """A frame of the run's CAN trace (``msg.is_rx`` says its direction)."""
        (self.received if msg.is_rx else self.sent).take(msg)

    on_message_received = can  # a python-can Listener's method: the recording as a CAN trace

    # ------------------------------------------------------------------ the Recorder's side
    @property
    def cycles(self) -> Any:
        return self.rings.cycles

    def publish_cycles(self, n: int) -> None:
        """A cycle's row is written (Recorder.add): the frames so far are its, and when the
        batch is full they go into the shared file and the counts are published. (All
        this runs in the loop's cycle: two statements.)"""
        self._marks += (len(self.sent.ids), len(self.received.ids), len(self._frames))
        if n >= self._flush_at:
            self._publish(n)

    def _publish(self, n: int, t_end: float | None = None) -> None:
        """The batch to the shared file: each mark at its row's time (``t_end``: a last
        mark for the frames after the last row, at that time)."""
        marks, k = self._marks, len(self._marks) // 3 - (t_end is not None)
        n = min(n, len(self.rings.cycles))  # beyond: rows the Recorder keeps to itself
        if not self.note:
            try:
                times = self.rings.cycles[max(n - k, 0) : n, 0]
                if t_end is not None:
                    times = np.append(times, t_end)
                self.rings.add_cycles(times, marks, self.sent, self.received, self._frames, n)
            except Exception as err:  # a recording never stops a run: it stops, and says so
                self.note = f"the recording stopped at cycle {n}: {type(err).__name__}: {err}"
                self._loop.events.internal_error("recording (frames)", self.note, err)
        self.sent.clear()
        self.received.clear()
        self._frames.clear()
        marks.clear()
        # The next batch: in lockstep with no live view LOCKSTEP_BATCH_CYCLES; else BATCH_S
        # of cycles at the rate this one came, at most BATCH_CYCLES.
        now = time.monotonic()
        if self._lockstep:
            self._flush_at = n + LOCKSTEP_BATCH_CYCLES
        else:
            rate = k / max(now - self._batch_started, 1e-6)
            self._flush_at = n + max(1, min(BATCH_CYCLES, int(rate * BATCH_S)))
        self._batch_started = now

    def event(self, name: str, fields: dict[str, object]) -> None:
        if name == "internal_error":
            fields = {k: v for k, v in fields.items() if k != "traceback"}
        self.process.send(("event", self.run, self.clock(), name, dict(fields)))

    # ------------------------------------------------------------------ end
    def close(self) -> dict[str, Any]:
        """The run is over (its cycles.csv written): the rows back in the run's own memory,
        the recorder told to finish the file. Returns what meta.json says of it."""
        if self._recorder is not None:
            # The batch so far, and the frames after the last cycle, at the time now.
            self._marks += (len(self.sent.ids), len(self.received.ids), len(self._frames))
            self._publish(self._recorder.n, t_end=self.clock())
            self._recorder.unshare()
        sent = self.process.send(("end", self.run))
        if not sent and not self.note:
            self.note = self.process.error
        if not self.process.alive and not self.note:
            self.note = "the recorder process ended before it had finished this run's file"
        self.rings.close()
        if not self.process.alive:
            self.rings.unlink()  # else the recorder removes it once it has it mapped
        return {"file": self.path.name, "complete": not self.note, "note": self.note}


def _columns() -> tuple[str, ...]:
    from hilctl.control.recorder import COLUMNS

    return COLUMNS
