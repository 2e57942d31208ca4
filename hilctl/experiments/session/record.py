"""One recorded run of a session, and the files it leaves in its directory.

``cycles.csv`` (one row per cycle, units in the column names: pandas ``read_csv`` and
MATLAB ``readtable`` read it as it is), ``can.asc`` (the CAN trace, :mod:`hilctl.io.asc_trace`),
``run.mcap`` (:mod:`hilctl.recording`), ``config.json`` (the resolved config) and
``meta.json`` (package version, git revision, seed, controller, the run's figures and
faults). A run that did not finish keeps an ``INCOMPLETE`` file with the reason; what was
recorded up to the stop is on disk either way.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_sim.config import resolved_dump
from hilctl.config import HilctlConfig
from hilctl.control.observer import CycleObserver, Observers, RunObserver
from hilctl.control.recorder import COLUMNS
from hilctl.control.run import Runner, RunResult
from hilctl.core.planner import Plan
from hilctl.errors import HilctlError
from hilctl.experiments.report.runs import INCOMPLETE
from hilctl.experiments.session.disk import DiskWatch, Reserve
from hilctl.experiments.session.file import RunSpec
from hilctl.io.asc_trace import AscTrace, CanTrace
from hilctl.jsonout import write_json
from hilctl.provenance import revision, version
from hilctl.recording import RecorderProcess, Recording, RecordingLost

_log = logging.getLogger("hilctl.experiments.session")


@dataclass(frozen=True)
class RunOutcome:
    """How a recorded run ended, for the session to go on or stop."""

    complete: bool
    interrupted: bool


class CycleRows(CycleObserver):
    """Every row of a run as the loop hands it over (a run observer): what cycles.csv is
    written from, whatever way the run ends, a runner that raises included."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, ...]] = []

    def on_cycle(self, row: tuple[float, ...]) -> None:
        self.rows.append(row)


def write_cycles(path: Path, rows: list[tuple[float, ...]]) -> int:
    """The rows as CSV, units in the header's column names; returns how many."""
    data = np.asarray(rows, dtype=np.float64).reshape(-1, len(COLUMNS))
    np.savetxt(path, data, delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.9g")
    return len(rows)


def record_run(
    cfg: HilctlConfig,
    spec: RunSpec,
    plan: Plan,
    runner: Runner,
    recorder: RecorderProcess | None,
    *,
    lockstep: bool,
    submitted_by: dict[str, int] | None = None,
    reserve: Reserve | None = None,
) -> RunOutcome:
    """Run ``spec`` through ``runner`` into its directory (made by the caller), recorded
    through ``recorder`` (None: no run.mcap). ``lockstep``: the run's CAN trace is stamped
    in run time. ``submitted_by``: the daemon's client (uid, pid), in meta.json and, as an
    ``operator_request`` event, in the recording. ``reserve``: the session's, given up if
    the disk fills (:mod:`.disk`), so that the run's last files fit.

    Every file is written whatever happened before it: a write that fails (a full disk)
    is a fault in meta.json and INCOMPLETE, never an exception out of here."""
    run_dir = spec.run_dir
    (run_dir / INCOMPLETE).write_text("running\n", encoding="utf-8")
    write_json(run_dir / "config.json", resolved_dump(cfg))
    identity = {
        "hilctl_version": version(), "git_revision": revision(), "seed": str(spec.seed),
        "session": run_dir.parent.name, "run": run_dir.name, "group": spec.group.name,
        "controller": spec.group.controller,
    }  # fmt: skip
    if submitted_by is not None:
        identity["submitted_by"] = f"uid {submitted_by['uid']}, pid {submitted_by['pid']}"
    trace = AscTrace(str(run_dir / "can.asc"))
    recording, why_not = _start_recording(recorder, run_dir, cfg, plan, identity, lockstep)
    cycles = CycleRows()
    watching: list[RunObserver] = [
        cycles, DiskWatch(run_dir, cfg.output), CanTrace(trace, run_time=lockstep)
    ]  # fmt: skip
    if recording is not None:
        watching.append(recording)
        if submitted_by is not None:
            recording.on_event(0.0, "operator_request", {"request": "submit", **submitted_by})
    observer = Observers(*watching)
    result = RunResult({})
    if recorder is not None and recording is None:  # asked to record, and it cannot: no run
        why = f"recording failed: {why_not}"
        result = RunResult({"state": "not started", "stop_reason": why, "faults": [why]})
        runner = _not_run(result)
    unwritten: list[str] = []  # the run's files that could not be written (faults too)
    rows = 0
    try:
        result = runner(cfg, spec.group.controller, spec.seed, plan, observer)
    except HilctlError:
        raise  # not ready, a device refused: the session says so
    except Exception as err:  # a bug outside the loop's own guards: this run ends
        reason = f"internal error: {type(err).__name__}: {err}"
        _log.exception("%s in the run %s", reason, run_dir)
        result = RunResult({"state": "safe_stop", "stop_reason": reason, "faults": [reason]})
    finally:
        if reserve is not None and str(result.figures.get("stop_reason", "")).startswith(
            "disk full"
        ):
            reserve.release()  # room for what follows
        unwritten += _attempt("can.asc", trace.stop)
        try:
            rows = write_cycles(run_dir / "cycles.csv", cycles.rows)
        except OSError as err:
            unwritten += _unwritten("cycles.csv", err)
        if recording is not None:
            said = result.figures.get("end_effector")
            if said:  # who the end effector said it was, with the run's file
                with contextlib.suppress(RecordingLost):
                    recording.on_event(recording.t_s, "end_effector_identity", said)
            recorded = recording.close()
        else:
            recorded = {"file": None, "complete": False, "note": why_not}
    figures = result.figures
    complete = figures.get("state") == "done" and not result.interrupted and not unwritten
    if recorder is not None and not recorded["complete"]:  # asked to record: not whole
        complete = False
        unwritten.append(f"run.mcap not complete: {recorded['note']}")
    faults: list[str] = [*figures.get("faults", []), *unwritten]
    meta = {
        "group": spec.group.name,
        "controller": spec.group.controller,
        "repetition": spec.rep + 1,
        "seed": spec.seed,
        "submitted_by": submitted_by,
        "hilctl_version": identity["hilctl_version"],
        "git_revision": identity["git_revision"],
        "python": sys.version.split()[0],
        "rows": rows,
        "complete": complete,
        "faults": faults,
        "recording": recorded,
        "result": figures,
    }
    unwritten += _attempt("meta.json", lambda: write_json(run_dir / "meta.json", meta))
    if complete and not unwritten:
        (run_dir / INCOMPLETE).unlink()
    else:
        said = [*faults, *(u for u in unwritten if u not in faults)]
        reason = "; ".join(said) or "did not finish"
        _attempt(INCOMPLETE, lambda: (run_dir / INCOMPLETE).write_text(reason + "\n", "utf-8"))
    return RunOutcome(complete and not unwritten, result.interrupted)


def _not_run(result: RunResult) -> Runner:
    """A runner that runs nothing: the run could not be recorded."""

    def run(
        cfg: HilctlConfig, controller: str, seed: int, plan: Plan, observer: RunObserver | None
    ) -> RunResult:
        return result

    return run


def _attempt(what: str, write: Callable[[], object]) -> list[str]:
    """``write()``; a failure of it as a fault to record ([] if it went well)."""
    try:
        write()
    except OSError as err:
        return _unwritten(what, err)
    return []


def _unwritten(what: str, err: OSError) -> list[str]:
    _log.error("%s could not be written: %s", what, err)
    kind = "disk full" if err.errno == errno.ENOSPC else "cannot write"
    return [f"{kind}: {what} not written ({err.strerror or err})"]


def _start_recording(
    recorder: RecorderProcess | None,
    run_dir: Path,
    cfg: HilctlConfig,
    plan: Plan,
    identity: dict[str, str],
    lockstep: bool,
) -> tuple[Recording | None, str]:
    """The run's ``run.mcap`` recording, or None and why not (the run goes on without it)."""
    if recorder is None:
        return None, "not recorded"
    try:
        return Recording.start(recorder, run_dir, cfg, plan, identity, lockstep=lockstep), ""
    except (OSError, ValueError) as err:
        return None, f"no recording: {err}"
