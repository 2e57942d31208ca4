"""The daemon's sessions: at most one waiting and one running, and what the last one gave.

``submit`` runs in the control socket's thread and ``run`` in the main thread; the lock
guards the hand-over, and the daemon's check of whether a run may start happens under it.
A session that fails, or a bug in one, ends that session (recorded in ``last_session``),
never the daemon.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hilctl.control.run import Runner
from hilctl.errors import HilctlError
from hilctl.experiments.session import (
    PreparedSession,
    SessionFile,
    create_session_dir,
    load_session,
    run_prepared,
)
from hilctl.recording import RecorderProcess
from hilctl.service.notify import Notifier
from hilctl.service.requests import Reply, refused


class SessionQueue:
    def __init__(self, log: Any, notifier: Notifier) -> None:
        self.log, self.notifier = log, notifier
        self.lock = threading.Lock()
        self.pending: PreparedSession | None = None
        self.session_dir: Path | None = None  # the running session's directory
        self.run_label = ""
        #: The last session that ended: its directory and how it ended (None before one).
        self.last_session: dict[str, str] | None = None

    def submit(self, path: str, out: str, refusal: Callable[[str], str]) -> Reply:
        """Accept the session file ``path`` (its directory made under ``out``) unless one is
        waiting or running, or ``refusal(clock)`` says why not ("" if it may)."""
        with self.lock:
            if self.session_dir is not None or self.pending is not None:
                return refused(f"busy: a session is running ({self.session_dir})")
            why = refusal(session_clock(path))
            if why:
                return refused(why)
            try:
                self.pending = create_session_dir(path, out)
            except HilctlError as err:
                return refused(str(err))
            root = self.pending.root
        self.log.info("session accepted", session=path, dir=str(root))
        return {"ok": True, "dir": str(root)}

    def waiting_clock(self) -> str | None:
        """The clock of the session waiting to run (None: none waits)."""
        with self.lock:
            return self.pending.session.session.clock if self.pending is not None else None

    def pending_dir(self) -> Path | None:
        """The directory of the session accepted and waiting to run (None: none waits)."""
        with self.lock:
            return self.pending.root if self.pending is not None else None

    def run(
        self,
        start: Callable[[SessionFile], str],
        runner_for: Callable[[str], Runner],
        recorder: RecorderProcess | None,
        interrupted: Callable[[], str],
    ) -> None:
        """The waiting session, run whole. ``start(session)``, under the lock, says why it
        cannot start now ("" if it starts: the daemon is running it)."""
        with self.lock:
            assert self.pending is not None
            prepared, self.pending = self.pending, None
            why = start(prepared.session)
            if not why:
                self.session_dir = prepared.root
        root = prepared.root
        if why:
            self.last_session = {"dir": str(root), "result": f"not started: {why}"}
            self.log.error("session not started", dir=str(root), reason=why)
            return
        clock = prepared.session.session.clock
        self.log.info("session started", dir=str(root), clock=clock)
        try:
            ok, stopped = run_prepared(
                prepared, runner_for(clock), recorder, lockstep=clock == "lockstep",
                progress=self._progress, stop=interrupted,
            )  # fmt: skip
            if stopped:
                result = f"interrupted: {interrupted()}"
            else:
                result = "complete" if ok else "ended by a fault (see the runs' INCOMPLETE)"
        except HilctlError as err:
            result = f"failed: {err}"
        except Exception as err:  # a bug: the session ends, the daemon stays up
            self.log.exception("internal error in a session", dir=str(root))
            result = f"failed: internal error: {type(err).__name__}: {err}"
        self.last_session = {"dir": str(root), "result": result}
        self.log.info("session ended", dir=str(root), result=result)
        self.session_dir, self.run_label = None, ""

    def _progress(self, label: str, done: int, total: int) -> None:
        self.run_label = f"{label} [{done}/{total}]"
        self.notifier.status(f"running: {self.run_label}")
        self.log.info("run", run=label, done=done, total=total)


def session_clock(path: str) -> str:
    """The clock of the session file at ``path`` ("" if it does not load)."""
    try:
        return load_session(path)[0].session.clock
    except HilctlError:
        return ""
