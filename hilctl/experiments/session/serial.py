"""A session's runs one after the other, in this process: ``session run --jobs 1`` and the
daemon's sessions (lockstep or real time, by the runner they are given)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from hilctl.config import HilctlConfig
from hilctl.control.drive_identification import identified
from hilctl.control.observer import RunObserver
from hilctl.control.run import Runner, RunResult
from hilctl.core.planner import Plan
from hilctl.errors import DiskFullError
from hilctl.experiments.report import write_report
from hilctl.experiments.session.disk import Reserve, check_room
from hilctl.experiments.session.file import PreparedSession
from hilctl.experiments.session.record import record_run
from hilctl.experiments.simulate import nominal_plan, run_lockstep
from hilctl.recording import RecorderProcess

#: A session's progress: (what runs now, runs done, runs in all).
Progress = Callable[[str, int, int], None]


def lockstep_runner(stop: Callable[[], str], poll: Callable[[], None] | None = None) -> Runner:
    """The lockstep runner: firmware_sim in this process on a lockstep bus, whatever the
    scenario's ``[can]`` says; ``stop`` asked and ``poll`` run every 20 ticks."""

    def run(
        cfg: HilctlConfig, controller: str, seed: int, plan: Plan, observer: RunObserver | None
    ) -> RunResult:
        lock = cfg.model_copy(update={"can": cfg.can.model_copy(update={"interface": "virtual"})})
        return run_lockstep(lock, controller, seed, plan, observer=observer, stop=stop, poll=poll)

    return run


def identifying(runner: Runner) -> Runner:
    """``runner`` for a drive-identify run: the identification fitted to what it recorded,
    in its figures (hilctl.control.drive_identification)."""

    def run(
        cfg: HilctlConfig, controller: str, seed: int, plan: Plan, observer: RunObserver | None
    ) -> RunResult:
        return identified(runner(cfg, controller, seed, plan, observer), cfg)

    return run


def run_prepared(
    prepared: PreparedSession,
    runner: Runner,
    recorder: RecorderProcess | None,
    *,
    lockstep: bool,
    progress: Progress | None = None,
    stop: Callable[[], str] = lambda: "",
    report: Callable[[Path], object] = write_report,
) -> tuple[bool, bool]:
    """The session's runs through ``runner``, recorded through ``recorder``, then the
    report (``report(root)``: the daemon writes it in a child process). A run that stops
    on a fault (or is interrupted) ends the session, and so does a reason from ``stop``
    between runs. Returns (every run complete, interrupted); DiskFullError, after the
    report, when the disk had no room for the next run."""
    plan = nominal_plan(prepared.cfg)
    specs = prepared.runs()
    s = prepared.session.session
    identify = s.kind == "drive-identify"
    if identify:
        runner = identifying(runner)
    reserve = Reserve(prepared.root, prepared.cfg.output)
    done, complete, interrupted = 0, True, False
    full: DiskFullError | None = None
    try:
        for spec in specs:
            if stop():
                interrupted = True
                break
            try:
                check_room(prepared.root, prepared.cfg.output)
            except DiskFullError as err:  # no run starts on a full disk
                full = err
                break
            spec.run_dir.mkdir()
            if progress is not None:
                label = f"{spec.label}/{len(specs) if identify else s.repetitions}"
                progress(label, done, len(specs))
            outcome = record_run(
                prepared.cfg, spec, plan, runner, recorder, lockstep=lockstep,
                submitted_by=prepared.submitted_by, reserve=reserve,
            )  # fmt: skip
            done += 1
            complete = complete and outcome.complete
            interrupted = outcome.interrupted
            if interrupted or not complete:
                break  # a fault ends the session: the rest would run on a stopped rig
    finally:
        reserve.release()
    if progress is not None:
        progress("report", done, len(specs))
    if done:
        report(prepared.root)
    if recorder is not None:
        recorder.sync()  # every run.mcap finished
    if full is not None:
        raise full
    return complete and not interrupted and done == len(specs), interrupted
