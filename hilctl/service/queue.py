"""The daemon's sessions: at most one waiting and one running, and what the last one gave.

``submit`` runs in the control socket's thread and ``run`` in the main thread; the lock
guards the hand-over, and the daemon's check of whether a run may start happens under it.
A session that fails, or a bug in one, ends that session (recorded in ``last_session``),
never the daemon.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hilctl.config.models import OutputConfig
from hilctl.control.run import Runner
from hilctl.errors import HilctlError
from hilctl.experiments.session import (
    PreparedSession,
    SessionFile,
    Submission,
    faulted_run,
    prepare_submission,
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
        self.last_session: dict[str, Any] | None = None
        #: Sessions accepted since the daemon started; each one's number is in its submit's
        #: reply and in ``last_session`` once it ends (a directory may be made again).
        self.accepted = 0
        self._pending_number = 0

    def submit(
        self,
        submission: Submission,
        out: str,
        refusal: Callable[[str], str],
        by: dict[str, int] | None = None,
        output: OutputConfig | None = None,
    ) -> Reply:
        """Accept the session (its directory made under ``out``) unless one is waiting or
        running (a second is refused: one at a time), or ``refusal(clock)`` says why not
        ("" if it may). ``by``: who submitted it (recorded with its runs)."""
        with self.lock:
            if self.session_dir is not None or self.pending is not None:
                busy = self.session_dir or (self.pending.root if self.pending else "")
                return refused(f"busy: a session is running or waiting ({busy})")
            try:
                session, _ = submission.parse()
                why = refusal(session.session.clock)
                if why:
                    return refused(why)
                self.pending = prepare_submission(submission, out, by, output)
            except HilctlError as err:
                return refused(str(err))
            root = self.pending.root
            self.accepted += 1
            number = self._pending_number = self.accepted
        self.log.info(
            "session accepted", session=submission.session_file, dir=str(root), number=number
        )
        return {"ok": True, "dir": str(root), "number": number}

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
        service: Callable[[], None] = lambda: None,
    ) -> None:
        """The waiting session, run whole. ``start(session)``, under the lock, says why it
        cannot start now ("" if it starts: the daemon is running it). ``service`` is called
        while the report is written (the daemon reads its devices meanwhile)."""
        with self.lock:
            assert self.pending is not None
            prepared, self.pending = self.pending, None
            number = self._pending_number
            why = start(prepared.session)
            if not why:
                self.session_dir = prepared.root
        root = prepared.root
        if why:
            self.last_session = {
                "dir": str(root),
                "result": f"not started: {why}",
                "number": number,
            }
            self.log.error("session not started", dir=str(root), reason=why)
            return
        clock = prepared.session.session.clock
        self.log.info("session started", dir=str(root), clock=clock)
        try:
            ok, stopped = run_prepared(
                prepared, runner_for(clock), recorder, lockstep=clock == "lockstep",
                progress=self._progress, stop=interrupted,
                report=lambda root: report_in_child(root, service),
            )  # fmt: skip
            if stopped:
                result = f"interrupted: {interrupted()}"
            else:
                result = "complete" if ok else "fault at {}: {}".format(*faulted_run(root))
        except HilctlError as err:
            result = f"failed: {err}"
        except Exception as err:  # a bug: the session ends, the daemon stays up
            self.log.exception("internal error in a session", dir=str(root))
            result = f"failed: internal error: {type(err).__name__}: {err}"
        self.last_session = {"dir": str(root), "result": result, "number": number}
        self.log.info("session ended", dir=str(root), result=result)
        self.session_dir, self.run_label = None, ""

    def _progress(self, label: str, done: int, total: int) -> None:
        self.run_label = f"{label} [{done}/{total}]"
        self.notifier.status(f"running: {self.run_label}")
        self.log.info("run", run=label, done=done, total=total)


#: How long a session's report may take in its child process (s), and how often the daemon
#: is served meanwhile.
REPORT_TIMEOUT_S = 600.0
SERVICE_EVERY_S = 0.05


def report_in_child(root: Path, service: Callable[[], None] = lambda: None) -> None:
    """The session's report, written by ``hilctl report`` in a child process: the plotting
    library and the figures never enter the daemon's memory, which is locked, and the child
    runs at the main thread's ordinary priority. ``service`` is called every
    :data:`SERVICE_EVERY_S` while it works. HilctlError (one line) if it fails."""
    with tempfile.TemporaryFile("w+", encoding="utf-8") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "hilctl", "report", str(root)],
            stdout=subprocess.DEVNULL, stderr=err, stdin=subprocess.DEVNULL, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + REPORT_TIMEOUT_S
        while proc.poll() is None:
            if time.monotonic() > deadline:
                proc.kill()
                proc.wait()
                raise HilctlError(f"the report of {root}: not done in {REPORT_TIMEOUT_S:g} s")
            service()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(SERVICE_EVERY_S)
        if proc.returncode != 0:
            err.seek(0)
            lines = err.read().strip().splitlines()
            raise HilctlError(f"the report of {root}: {lines[-1] if lines else 'failed'}")
