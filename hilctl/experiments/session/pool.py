"""A session's lockstep runs spread over worker processes (``session run --jobs N``).

Runs are independent (each has its own seed and plant), so the results are those of one at
a time. Each worker is a process of its own that records its runs through a recorder
process of its own, takes one run at a time over a pipe and answers with how it ended. A
faulted or interrupted run ends the session: no run starts after it (runs not started have
no directory), the runs under way finish. SIGINT or SIGTERM: every worker is told (SIGTERM),
stops its run safely at its next poll and records it as interrupted.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection
import os
import signal
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from hilctl.core.planner import Plan
from hilctl.errors import DiskFullError
from hilctl.experiments.session.disk import Reserve, check_room
from hilctl.experiments.session.file import PreparedSession, RunSpec
from hilctl.experiments.session.record import INCOMPLETE, RunOutcome, record_run
from hilctl.experiments.session.serial import Progress, lockstep_runner
from hilctl.experiments.simulate import nominal_plan
from hilctl.experiments.stopping import StopSignals
from hilctl.recording import RecorderProcess

#: How long the parent waits for a worker's answer before it asks ``stop`` again (s).
WAIT_S = 0.2
#: How long a worker may take to end once told (its recorder finishing its files) (s).
JOIN_S = 60.0


def _worker(conn: Connection, prepared: PreparedSession, plan: Plan, reserve: Reserve) -> None:
    """A worker's life: its runs, one at a time, until it is sent None."""
    with StopSignals() as stop, RecorderProcess() as recorder:
        runner = lockstep_runner(stop)
        while True:
            try:
                spec = conn.recv()
            except EOFError:
                return  # the parent is gone
            if spec is None:
                return
            outcome = record_run(
                prepared.cfg, spec, plan, runner, recorder, lockstep=True, reserve=reserve
            )
            conn.send(outcome)


def run_parallel(
    prepared: PreparedSession,
    jobs: int,
    stop: Callable[[], str],
    progress: Progress | None = None,
) -> tuple[bool, bool]:
    """Every run of the session on ``jobs`` workers; returns (every run complete,
    interrupted). The report is the caller's. DiskFullError (the runs under way finished
    first) when the disk has no room for the next run."""
    specs = prepared.runs()
    todo = list(reversed(specs))
    plan = nominal_plan(prepared.cfg)
    output = prepared.cfg.output
    reserve = Reserve(prepared.root, output)
    full: DiskFullError | None = None
    context = multiprocessing.get_context("fork")
    workers: list[tuple[Any, Connection]] = []
    for _ in range(max(1, min(jobs, len(specs)))):
        ours, theirs = context.Pipe()
        args = (theirs, prepared, plan, reserve)
        proc = context.Process(target=_worker, args=args, name="run-worker")
        proc.start()
        theirs.close()
        workers.append((proc, ours))
    busy: dict[Connection, RunSpec] = {}
    done, complete, interrupted, ended, told = 0, True, False, False, False
    reps = prepared.session.session.repetitions
    if progress is not None:
        progress(f"{len(workers)} runs at a time", 0, len(specs))
    try:
        for _, conn in workers:
            full = full or _dispatch(conn, todo, busy, prepared)
        while busy:
            if stop() and not told:
                told = interrupted = True
                for proc, _ in workers:
                    with contextlib.suppress(OSError):
                        os.kill(proc.pid, signal.SIGTERM)
            for ready in multiprocessing.connection.wait(list(busy), WAIT_S):
                conn = next(c for c in busy if c is ready)
                spec = busy.pop(conn)
                outcome = _answer(conn, spec)
                done += 1
                complete = complete and outcome.complete
                interrupted = interrupted or outcome.interrupted
                ended = ended or not outcome.complete or outcome.interrupted
                if progress is not None:
                    progress(f"{spec.label}/{reps}", done, len(specs))
                if not (ended or told or full):
                    full = _dispatch(conn, todo, busy, prepared)
    finally:
        for _, conn in workers:
            with contextlib.suppress(OSError):
                conn.send(None)
        for proc, conn in workers:
            proc.join(JOIN_S)
            if proc.is_alive():
                proc.kill()
                proc.join()
            conn.close()
        reserve.release()
    if full is not None:
        raise full
    return complete and done == len(specs), interrupted


def _dispatch(
    conn: Connection, todo: list[RunSpec], busy: dict[Connection, RunSpec],
    prepared: PreparedSession,
) -> DiskFullError | None:  # fmt: skip
    """The next run to this worker, its directory made now; none on a full disk (the
    error returned)."""
    if not todo:
        return None
    try:
        check_room(prepared.root, prepared.cfg.output)
    except DiskFullError as err:
        todo.clear()
        return err
    spec = todo.pop()
    spec.run_dir.mkdir()
    conn.send(spec)
    busy[conn] = spec
    return None


def _answer(conn: Connection, spec: RunSpec) -> RunOutcome:
    """A worker's answer; a worker that died (killed, out of memory) mid-run leaves its run
    incomplete, and says so."""
    try:
        outcome: RunOutcome = conn.recv()
        return outcome
    except (EOFError, OSError):
        (spec.run_dir / INCOMPLETE).write_text("its worker process died\n", encoding="utf-8")
        return RunOutcome(complete=False, interrupted=False)
