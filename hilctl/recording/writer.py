"""The recorder process: it reads each recorded run's shared columns (:mod:`.rings`) and
writes them into the run's ``run.mcap`` (:mod:`.encode`), and, when the daemon has a
``[live]`` section enabled, to the Foxglove WebSocket server it hosts (:mod:`.live`).

It runs apart from the control loop (its own process, so its JSON encoding never holds the
loop's GIL) and takes its orders on a pipe (:mod:`.process`): ``("start", RunStart)``,
``("event", run, t_s, name, fields)``, ``("end", run)``, ``("sync",)`` (answered
``("synced",)`` once every order before it is carried out: every run ended before it has its
file finished), ``("stop",)``. When the pipe closes (its owner is gone, even by SIGKILL) it
writes what the columns still hold, closes every file and exits. MCAP chunks are flushed at
least every :data:`~.encode.FLUSH_S`, so that a recorder killed outright loses at most that
last chunk and leaves a file that a streaming reader opens.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
import orjson

from hilctl.recording import topics
from hilctl.recording.encode import RunFile, drain, finish, log_message, open_run, room_left
from hilctl.recording.live import Live
from hilctl.recording.process import FINAL_ROOM_BYTES, RunStart

#: How often the columns are read (s).
POLL_S = 0.02


def serve(conn: Connection, live: dict[str, Any] | None) -> None:
    """The process's main loop (see the module doc)."""
    view = Live(**live) if live else None
    if view is not None:
        conn.send(("live", view.port))
    recorder = _Recorder(conn, view)
    try:
        while True:
            closed = False
            try:
                while conn.poll(POLL_S if not recorder.runs else 0):
                    message = conn.recv()
                    if message[0] == "stop":
                        closed = True
                        break
                    if message[0] == "sync":
                        recorder.say(("synced",))
                        continue
                    recorder.handle(message)
            except (EOFError, OSError):
                closed = True  # the owner is gone: finish what there is
            for name in list(recorder.runs):
                recorder.drain(name)
            if closed:
                break
            if recorder.runs:
                time.sleep(POLL_S)
    finally:
        for name in list(recorder.runs):
            finish(recorder.runs.pop(name), view)
        if view is not None:
            view.close()


class _Recorder:
    """The runs this process writes, and what it tells their owner of each: ``("failed",
    run, why)`` when it stops writing a file before its end (a full disk, an error), and
    ``("closed", run, whole, note)`` once the owner's ``("end", run)`` is carried out."""

    def __init__(self, conn: Connection, view: Live | None) -> None:
        self.conn, self.view = conn, view
        self.runs: dict[str, RunFile] = {}
        self.failed: dict[str, str] = {}

    def say(self, message: tuple[Any, ...]) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.conn.send(message)

    def handle(self, message: tuple[Any, ...]) -> None:
        kind, view = message[0], self.view
        if kind == "start":
            start: RunStart = message[1]
            self.failed.pop(start.run, None)
            try:
                self.runs[start.run] = open_run(start)
            except Exception as err:
                self._fail(start.run, f"the recording could not start: {err}")
                return
            if view is not None:
                view.new_run()
        elif kind == "event" and message[1] in self.runs:
            _, name, t_s, event, fields = message
            payload = orjson.dumps({"t_s": t_s, "event": event, **fields}, default=str)
            try:
                log_message(self.runs[name], view, topics.EVENTS, t_s, payload)
            except Exception as err:
                self._stop(name, f"{type(err).__name__}: {err}")
        elif kind == "end":
            name = message[1]
            if name in self.runs:
                self.drain(name, final=True)
            if name in self.runs:
                whole, note = finish(self.runs.pop(name), view)
                self.say(("closed", name, whole, note))
            else:
                why = self.failed.pop(name, "the recorder has no such file open")
                self.say(("closed", name, False, why))

    def drain(self, name: str, final: bool = False) -> None:
        """What ``name``'s columns hold now into its file. While the run goes on and the
        disk is short of room, nothing (the columns keep it, and the run stops on the full
        disk); at its end (``final``), all of it while the last chunk and the summary
        still fit, else the file is closed whole where it is, and the owner told."""
        run = self.runs[name]
        more = True
        while more:
            why = room_left(run, FINAL_ROOM_BYTES if final else None)
            if why and final:
                self._stop(name, why)
                return
            if why:
                return
            try:
                more = drain(run, self.view)
            except Exception as err:  # a bug, or a write refused: this file alone stops
                print(f"hilctl recorder: {run.start.path}: {err!r}", file=sys.stderr)
                self._stop(name, f"{type(err).__name__}: {err}")
                return

    def _stop(self, name: str, why: str) -> None:
        whole, note = finish(self.runs.pop(name), self.view)
        self._fail(name, why if whole else f"{why}; {note}")

    def _fail(self, name: str, why: str) -> None:
        self.failed[name] = why
        self.say(("failed", name, why))


def main(argv: list[str] | None = None) -> int:
    """``python -m hilctl.recording FD [LIVE_JSON]``: serve the connection on FD."""
    args = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the owner stops it, through the pipe
    # Never a real-time process, whatever its owner is (a SCHED_FIFO parent's child
    # inherits it, and would starve the loop and the end effector while it encodes), and
    # below every other: SCHED_IDLE runs only on a core no one else wants (a nice value
    # still takes a share of a core it shares with the run). Its columns hold the whole
    # run, so a recorder that waits loses nothing; the live view waits with it.
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    np.seterr(all="ignore")
    conn = Connection(int(args[0]))
    live = json.loads(args[1]) if len(args) > 1 else None
    try:
        serve(conn, live)
    except (OSError, RuntimeError) as err:  # the live view's port taken (foxglove raises
        # RuntimeError for that), say: one line, and the owner is told
        print(f"hilctl recorder: {err}", file=sys.stderr)
        with contextlib.suppress(OSError):
            conn.send(("error", str(err)))
        return 1
    return 0
