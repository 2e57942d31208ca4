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

from hilctl.errors import ConfigError, SessionInterrupted
from hilctl.experiments.report import write_report
from hilctl.experiments.session.file import (
    GroupSection,
    PreparedSession,
    RunSpec,
    SessionFile,
    create_session_dir,
    load_session,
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
        if jobs > 1:
            _, interrupted = run_parallel(prepared, jobs, stop, progress)
            if progress is not None:
                progress("report", len(prepared.runs()), len(prepared.runs()))
            write_report(prepared.root)
        else:
            with RecorderProcess() as recorder:
                _, interrupted = run_prepared(
                    prepared, lockstep_runner(stop), recorder, lockstep=True,
                    progress=progress, stop=stop,
                )  # fmt: skip
    if interrupted:
        raise SessionInterrupted(f"interrupted: {stop() or 'SIGINT'}")
    return prepared.root


__all__ = [
    "INCOMPLETE",
    "GroupSection",
    "PreparedSession",
    "RunOutcome",
    "RunSpec",
    "SessionFile",
    "create_session_dir",
    "default_jobs",
    "load_session",
    "lockstep_runner",
    "record_run",
    "run_parallel",
    "run_prepared",
    "run_session",
    "slug",
    "write_cycles",
]
