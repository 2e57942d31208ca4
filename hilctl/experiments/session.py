"""Experiment sessions (``hilctl session run``): groups × repetitions of closed-loop
insertions in lockstep simulation, each recorded, then a summary and a report.

A session file (TOML, validated like every config; keys in :class:`SessionFile`)::

    [session]
    name = "paper-2025"
    config = "../nominal.toml"        # the scenario, relative to this file
    repetitions = 5
    seed = 1                          # repetition r runs with seed + r

    [[groups]]
    name = "RL-APID"
    controller = "rl-apid"

Each run writes, under ``OUT/<name>-<UTC timestamp>/<group>-<rep>/``: ``cycles.csv`` (one row
per cycle, units in the column names: pandas ``read_csv`` and MATLAB ``readtable`` read it
as it is), ``can.asc`` (the CAN trace: python-can's ASCWriter, its lines made in batches,
:mod:`hilctl.io.asc_trace`), ``config.json`` (the resolved config) and ``meta.json``
(package version, git revision, seed, controller, the run's figures and faults). A run that
did not finish keeps an ``INCOMPLETE`` file with the reason; what was recorded up to the
stop is on disk either way. SIGINT or SIGTERM stops the current run safely and ends the
session (exit status 130).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import re
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import can
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from firmware_sim.config import load_scenario, resolved_dump
from hilctl import __version__
from hilctl.config import ControllerName, HilctlConfig, describe_error, first_error, read_toml
from hilctl.control.loop import ControlLoop
from hilctl.control.recorder import COLUMNS
from hilctl.errors import ConfigError, HilctlError, SessionInterrupted
from hilctl.experiments.simulate import nominal_plan, simulate
from hilctl.experiments.stopping import on_stop_signals
from hilctl.io.asc_trace import AscTrace

INCOMPLETE = "INCOMPLETE"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SessionSection(_Section):
    name: str = Field(min_length=1)
    config: str = "../nominal.toml"
    repetitions: int = Field(5, ge=1, le=1000)
    seed: int = 1
    #: lockstep: in-process simulation (``session run`` and the daemon); realtime: against
    #: the end effector on the bus (the daemon only: the rig, or firmware_sim in real time).
    clock: Literal["lockstep", "realtime"] = "lockstep"


class GroupSection(_Section):
    name: str = Field(min_length=1)
    controller: ControllerName


class SessionFile(_Section):
    session: SessionSection
    groups: list[GroupSection] = Field(min_length=1)


def load_session(path: str | Path) -> tuple[SessionFile, HilctlConfig]:
    """The session and its scenario config; ConfigError (one line) on any problem."""
    p = Path(path)
    data = read_toml(p)
    try:
        session = SessionFile.model_validate(data)
    except ValidationError as err:
        key, msg = describe_error(first_error(err.errors()), SessionFile)
        raise ConfigError(f"{p}: {key}: {msg}") from None
    names = [g.name for g in session.groups]
    if len(set(names)) != len(names):
        raise ConfigError(f"{p}: groups: group names must be unique")
    cfg, _ = load_scenario((p.parent / session.session.config).resolve())
    return session, cfg


def _git_revision() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower() or "group"


#: SIGTERM or SIGINT during a session: a flag, acted on at the running run's next poll
#: (every ``simulate.POLL_TICKS`` ticks: it stops safely and is recorded as interrupted) or
#: between runs. Never an exception raised wherever the signal lands: landing while a run's
#: files were being written, it left the run without its meta.json.
_stop_requested = False


def _request_stop(signum: int) -> None:
    global _stop_requested
    _stop_requested = True


def _raise_if_stop_requested() -> None:
    """A run's poll: the interrupt, raised where the run can stop safely."""
    if _stop_requested:
        raise SessionInterrupted("interrupted (SIGINT/SIGTERM)")


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[None]:
    global _stop_requested
    _stop_requested = False
    with on_stop_signals(_request_stop):
        yield


def write_cycles(path: Path, loop: ControlLoop) -> int:
    """The loop's cycle data as CSV; returns the number of rows."""
    rec = loop.recorder
    data = rec.data[: rec.n]
    header = ",".join(COLUMNS)
    np.savetxt(path, data, delimiter=",", header=header, comments="", fmt="%.9g")
    return int(rec.n)


#: One run: (cfg, controller, seed, plan, CAN trace listener, keep) → the run's figures.
#: It puts the ControlLoop in ``keep["loop"]`` as soon as it has one, and raises
#: SessionInterrupted after stopping safely when the run is interrupted.
Runner = Callable[[HilctlConfig, str, int, Any, Any, dict[str, Any]], dict[str, Any]]


def lockstep_runner(
    cfg: HilctlConfig, controller: str, seed: int, plan: Any, trace: Any, keep: dict[str, Any]
) -> dict[str, Any]:
    return simulate(
        cfg, controller, seed, plan, can_trace=trace, keep=keep, poll=_raise_if_stop_requested
    )


def create_session_dir(
    path: str | Path, out_dir: str | Path
) -> tuple[SessionFile, HilctlConfig, Path]:
    """Validate the session (ConfigError naming the bad key) and make its directory."""
    session, cfg = load_session(path)
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    root = Path(out_dir) / f"{_slug(session.session.name)}-{stamp}"
    n = 1
    while root.exists():  # two sessions within a second
        n += 1
        root = Path(out_dir) / f"{_slug(session.session.name)}-{stamp}-{n}"
    try:
        root.mkdir(parents=True, exist_ok=False)
    except OSError as err:
        raise HilctlError(
            f"{root}: cannot create the session directory: {err.strerror or err}"
        ) from None
    (root / "session.toml").write_text(Path(path).read_text(encoding="utf-8"), encoding="utf-8")
    return session, cfg, root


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
    included). Runs are independent (each has its own seed and plant), so ``jobs`` of them
    run at once in worker processes; the results are the same as one at a time. SIGTERM
    stops the current runs safely and ends the session (SessionInterrupted)."""
    session, _ = load_session(path)
    if session.session.clock == "realtime":
        raise ConfigError(
            f"{path}: session.clock: a realtime session runs against the end effector "
            "through the daemon: hilctl session submit"
        )
    session, cfg, root = create_session_dir(path, out_dir)
    jobs = default_jobs() if jobs is None else jobs
    if jobs > 1:
        _run_parallel(session, cfg, root, jobs, progress)
        return root
    with _stop_on_signals():
        run_prepared(session, cfg, root, lockstep_runner, progress, _stop_requested_now)
    return root


def _stop_requested_now() -> bool:
    return _stop_requested


def _worker_init() -> None:
    # A worker stops its run safely on SIGTERM (sent by the parent) or SIGINT (Ctrl-C
    # reaches the whole process group) and records it as interrupted; the pool's shutdown
    # then ends the worker.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: _request_stop(signum))


def _worker_run(job: tuple[Any, ...]) -> tuple[bool, bool]:
    cfg, group, seed, rep, plan, run_dir, revision = job
    return _one_run(cfg, group, seed, rep, plan, Path(run_dir), revision, lockstep_runner)


def _run_parallel(
    session: SessionFile,
    cfg: HilctlConfig,
    root: Path,
    jobs: int,
    progress: Callable[[str, int, int], None] | None,
) -> None:
    """:func:`run_prepared` with the runs spread over ``jobs`` worker processes. A faulted
    run ends the session: runs not yet started are cancelled (their directories are not
    made); runs under way finish."""
    import concurrent.futures as cf

    s = session.session
    plan = nominal_plan(cfg)
    revision = _git_revision()
    work = []
    for group in session.groups:
        for rep in range(s.repetitions):
            run_dir = root / f"{_slug(group.name)}-{rep + 1:02d}"
            work.append((f"{group.name} {rep + 1}/{s.repetitions}", group, rep, run_dir))
    total = len(work)
    interrupted = False
    futures: dict[cf.Future[tuple[bool, bool]], str] = {}
    reported = False
    from hilctl.experiments.report import write_report

    with _stop_on_signals():
        pool = cf.ProcessPoolExecutor(max_workers=jobs, initializer=_worker_init)
        try:
            for label, group, rep, run_dir in work:
                run_dir.mkdir()
                job = (cfg, group, s.seed + rep, rep, plan, str(run_dir), revision)
                futures[pool.submit(_worker_run, job)] = label
            if progress is not None:
                progress(f"{jobs} runs at a time", 0, total)
            pending = set(futures)
            done = 0
            while pending and not _stop_requested:
                finished, pending = cf.wait(pending, 0.2, cf.FIRST_COMPLETED)
                for fut in finished:
                    done += 1
                    was_interrupted, ok = fut.result()
                    if progress is not None:
                        progress(futures[fut], done, total)
                    if was_interrupted or not ok:
                        interrupted = interrupted or was_interrupted
                        _cancel_pending(futures, root)
            if _stop_requested:
                interrupted = True
                _cancel_pending(futures, root)
                for proc in list(getattr(pool, "_processes", {}).values()):
                    with contextlib.suppress(OSError):
                        proc.terminate()  # SIGTERM: the worker stops its run and records it
            else:
                # Every run has ended (its meta.json and cycles.csv written): the report is
                # made while the workers' recorders finish the run.mcap files.
                if progress is not None:
                    progress("report", total, total)
                write_report(root)
                reported = True
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    if not reported:
        if progress is not None:
            progress("report", total, total)
        write_report(root)
    if interrupted:
        raise SessionInterrupted("interrupted (SIGINT/SIGTERM)")


def _cancel_pending(futures: dict[Any, str], root: Path) -> None:
    for fut, label in futures.items():
        if fut.cancel():
            name, rep = label.rsplit(" ", 1)
            run_dir = root / f"{_slug(name)}-{int(rep.split('/')[0]):02d}"
            with contextlib.suppress(OSError):
                run_dir.rmdir()  # never started: nothing in it


def run_prepared(
    session: SessionFile,
    cfg: HilctlConfig,
    root: Path,
    runner: Runner,
    progress: Callable[[str, int, int], None] | None = None,
    stop_requested: Callable[[], bool] = lambda: False,
) -> bool:
    """The session's runs through ``runner``, then the report. A run that stops on a fault
    (or is interrupted) ends the session; returns True when every run completed. Re-raises
    SessionInterrupted after the report when interrupted (by the runner, or by
    ``stop_requested`` between runs)."""
    s = session.session
    plan = nominal_plan(cfg)
    revision = _git_revision()
    total = len(session.groups) * s.repetitions
    done = 0
    interrupted = False
    complete = True
    for group in session.groups:
        for rep in range(s.repetitions):
            if stop_requested():
                interrupted = True
                break
            run_dir = root / f"{_slug(group.name)}-{rep + 1:02d}"
            run_dir.mkdir()
            if progress is not None:
                progress(f"{group.name} {rep + 1}/{s.repetitions}", done, total)
            interrupted, ok = _one_run(
                cfg, group, s.seed + rep, rep, plan, run_dir, revision, runner
            )
            done += 1
            complete = complete and ok
            if interrupted or not ok:
                break  # a fault ends the session: the rest would run on a stopped rig
        if interrupted or not complete:
            break
    if progress is not None:
        progress("report", done, total)
    from hilctl.experiments.report import write_report
    from hilctl.recording import close_recorder

    close_recorder()  # every run.mcap finished

    write_report(root)
    if interrupted:
        raise SessionInterrupted("interrupted (SIGINT/SIGTERM)")
    return complete


def _one_run(
    cfg: HilctlConfig,
    group: GroupSection,
    seed: int,
    rep: int,
    plan: Any,
    run_dir: Path,
    revision: str,
    runner: Runner = lockstep_runner,
) -> tuple[bool, bool]:
    """One recorded run; returns (interrupted, complete)."""
    (run_dir / INCOMPLETE).write_text("running\n", encoding="utf-8")
    (run_dir / "config.json").write_text(json.dumps(resolved_dump(cfg), indent=1), encoding="utf-8")
    keep: dict[str, Any] = {}
    writer = AscTrace(str(run_dir / "can.asc"))
    identity = {
        "hilctl_version": __version__, "git_revision": revision, "seed": str(seed),
        "session": run_dir.parent.name, "run": run_dir.name, "group": group.name,
        "controller": group.controller,
    }  # fmt: skip
    recording, why_not = _start_recording(run_dir, cfg, plan, identity)
    trace: Any = writer
    if recording is not None:
        keep["attach"] = recording.attach
        trace = _Tee(writer, recording)
    result: dict[str, Any] = {}
    interrupted = False
    try:
        result = runner(cfg, group.controller, seed, plan, trace, keep)
    except SessionInterrupted:
        interrupted = True
    except HilctlError:
        raise  # not ready, a device refused: the session says so
    except Exception as err:  # a bug outside the loop's own guards: this run ends safely
        reason = f"internal error: {type(err).__name__}: {err}"
        loop = keep.get("loop")
        if loop is not None:
            loop.internal_error("session runner", err)  # logged, and stopped if it was not
        result = {"state": "safe_stop", "stop_reason": reason, "faults": [reason]}
    finally:
        writer.stop()
        loop = keep.get("loop")
        rows = write_cycles(run_dir / "cycles.csv", loop) if loop is not None else 0
        if recording is not None:
            recorded = recording.close()
        else:
            recorded = {"file": None, "complete": False, "note": why_not}
    complete = bool(result) and result.get("state") == "done" and not interrupted
    meta = {
        "group": group.name,
        "controller": group.controller,
        "repetition": rep + 1,
        "seed": seed,
        "hilctl_version": __version__,
        "git_revision": revision,
        "python": sys.version.split()[0],
        "rows": rows,
        "complete": complete,
        "faults": result.get("faults", ["interrupted (SIGINT/SIGTERM)"] if interrupted else []),
        "recording": recorded,
        "result": result,
    }
    (run_dir / "meta.json").write_text(
        json.dumps(_clean(meta), indent=1, default=str), encoding="utf-8"
    )
    if complete:
        (run_dir / INCOMPLETE).unlink()
    else:
        reason = "; ".join(meta["faults"]) or "did not finish"
        (run_dir / INCOMPLETE).write_text(reason + "\n", encoding="utf-8")
    return interrupted, complete


class _Tee(can.Listener):
    """The run's CAN trace to the ASC file and to the recording."""

    def __init__(self, writer: can.Listener, recording: Any) -> None:
        self.writer, self.recording = writer, recording

    def on_message_received(self, msg: can.Message) -> None:
        self.writer.on_message_received(msg)
        self.recording.can(msg)


def _start_recording(
    run_dir: Path, cfg: HilctlConfig, plan: Any, identity: dict[str, str]
) -> tuple[Any, str]:
    """The run's ``run.mcap`` recording, or None and why not (the run goes on without it)."""
    from hilctl import recording

    try:
        return recording.Recording.start(recording.recorder(), run_dir, cfg, plan, identity), ""
    except (OSError, ValueError) as err:
        return None, f"no recording: {err}"


def _clean(v: Any) -> Any:
    """JSON-safe: NaN and infinities become null (strict JSON readers refuse NaN)."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, float | np.floating):
        return float(v) if np.isfinite(v) else None
    return v
