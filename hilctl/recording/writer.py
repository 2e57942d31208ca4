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
from hilctl.recording.encode import RunFile, drain, finish, log_message, open_run
from hilctl.recording.live import Live
from hilctl.recording.process import RunStart

#: How often the columns are read (s).
POLL_S = 0.02


def serve(conn: Connection, live: dict[str, Any] | None) -> None:
    """The process's main loop (see the module doc)."""
    view = Live(**live) if live else None
    if view is not None:
        conn.send(("live", view.port))
    runs: dict[str, RunFile] = {}
    try:
        while True:
            closed = False
            try:
                while conn.poll(POLL_S if not runs else 0):
                    message = conn.recv()
                    if message[0] == "stop":
                        closed = True
                        break
                    if message[0] == "sync":
                        conn.send(("synced",))
                        continue
                    _handle(message, runs, view)
            except (EOFError, OSError):
                closed = True  # the owner is gone: finish what there is
            for name, run in list(runs.items()):
                try:
                    drain(run, view)
                except Exception as err:  # a bug here must not take the other runs along
                    print(f"hilctl recorder: {run.start.path}: {err!r}", file=sys.stderr)
                    finish(runs.pop(name), view)
            if closed:
                break
            if runs:
                time.sleep(POLL_S)
    finally:
        for name in list(runs):
            finish(runs.pop(name), view)
        if view is not None:
            view.close()


def _handle(message: tuple[Any, ...], runs: dict[str, RunFile], view: Live | None) -> None:
    kind = message[0]
    if kind == "start":
        start: RunStart = message[1]
        runs[start.run] = open_run(start)
        if view is not None:
            view.new_run()
    elif kind == "event" and message[1] in runs:
        _, name, t_s, event, fields = message
        run = runs[name]
        payload = orjson.dumps({"t_s": t_s, "event": event, **fields}, default=str)
        log_message(run, view, topics.EVENTS, t_s, payload)
    elif kind == "end" and message[1] in runs:
        run = runs.pop(message[1])
        drain(run, view)
        finish(run, view)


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
