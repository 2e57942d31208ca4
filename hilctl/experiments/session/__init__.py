"""Experiment sessions (``hilctl session run``): groups × repetitions of closed-loop
insertions in lockstep simulation, each recorded, then a summary and a report.

- :mod:`.file`: the session file and the session's directory;
- :mod:`.record`: one recorded run and the files it leaves;
- :mod:`.serial`: the runs one after the other (and the daemon's sessions);
- :mod:`.pool`: the runs spread over worker processes.

Each run is written under ``OUT/<name>-<UTC timestamp>/<group>-<rep>/``; the session
directory gets ``report.md``, its plots and ``summary.json`` (:mod:`hilctl.experiments.report`).
SIGINT or SIGTERM stops the current runs safely and ends the session (exit status 130).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from hilctl.errors import ConfigError, RunFailed, SessionInterrupted
from hilctl.experiments.report import write_report
from hilctl.experiments.session.file import (
    GroupSection,
    PreparedSession,
    RunSpec,
    SessionFile,
    Submission,
    create_session_dir,
    load_session,
    prepare_submission,
    slug,
)
from hilctl.experiments.session.pool import run_parallel
from hilctl.experiments.session.record import INCOMPLETE, RunOutcome, record_run, write_cycles
from hilctl.experiments.session.serial import lockstep_runner, run_prepared
from hilctl.experiments.stopping import StopSignals
from hilctl.recording import RecorderProcess


def default_jobs() -> int:
    """Parallel lockstep runs: one per core, at most 2 (the lab PC has 2 cores)."""
    return max(1, min(2, os.cpu_count() or 1))


def run_session(
    path: str | Path,
    out_dir: str | Path = "runs",
    progress: Callable[[str, int, int], None] | None = None,
    jobs: int | None = None,
) -> Path:
    """Run every group × repetition in lockstep; returns the session directory (report
    included). SIGINT or SIGTERM stops the current runs safely and ends the session: the
    report is written, then SessionInterrupted is raised."""
    session, _ = load_session(path)
    if session.session.clock == "realtime":
        raise ConfigError(
            f"{path}: session.clock: a realtime session runs against the end effector "
            "through the daemon: hilctl session submit"
        )
    prepared = create_session_dir(path, out_dir)
    jobs = default_jobs() if jobs is None else jobs
    with StopSignals() as stop:
        if jobs > 1 and len(prepared.runs()) > 1:
            try:
                complete, interrupted = run_parallel(prepared, jobs, stop, progress)
            finally:
                if any(spec.run_dir.exists() for spec in prepared.runs()):
                    if progress is not None:
                        progress("report", len(prepared.runs()), len(prepared.runs()))
                    write_report(prepared.root)
        else:
            with RecorderProcess() as recorder:
                complete, interrupted = run_prepared(
                    prepared, lockstep_runner(stop), recorder, lockstep=True,
                    progress=progress, stop=stop,
                )  # fmt: skip
    if interrupted:
        raise SessionInterrupted(f"interrupted: {stop() or 'SIGINT'}")
    if not complete:
        raise SessionFaulted(prepared.root)
    return prepared.root


class SessionFaulted(RunFailed):
    """A run of the session ended on a fault and the session there (its report is
    written): the CLI says which run and why, and exits 1."""

    def __init__(self, root: Path) -> None:
        self.root = root
        where, why = faulted_run(root)
        super().__init__(f"the session ended at {where}: {why} (report: {root / 'report.md'})")


def faulted_run(root: Path) -> tuple[str, str]:
    """The first run of the session in ``root`` that did not finish, and why (its
    INCOMPLETE's text); the session's name and "?" if none says."""
    first = next((d for d in sorted(root.iterdir()) if (d / INCOMPLETE).exists()), None)
    if first is None:
        return root.name, "?"
    return first.name, (first / INCOMPLETE).read_text(encoding="utf-8").strip()


__all__ = [
    "INCOMPLETE",
    "GroupSection",
    "PreparedSession",
    "RunOutcome",
    "RunSpec",
    "SessionFaulted",
    "SessionFile",
    "Submission",
    "create_session_dir",
    "default_jobs",
    "faulted_run",
    "load_session",
    "lockstep_runner",
    "prepare_submission",
    "record_run",
    "run_parallel",
    "run_prepared",
    "run_session",
    "slug",
    "write_cycles",
]
