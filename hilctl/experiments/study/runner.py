"""Running a study on Dask: every (patient, arm) one lockstep insertion on a worker, an
in-process local cluster by default or an existing scheduler (the lab's cluster, or SLURM
through dask-jobqueue); each finished run appended to ``runs.jsonl`` as it lands, which is
what ``--resume`` continues from."""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import tomli_w
from dask.distributed import Client, LocalCluster, as_completed

from hilctl.config import parse_config
from hilctl.control.loop import ControlLoop
from hilctl.errors import HilctlError, SessionInterrupted
from hilctl.experiments.session.file import slug
from hilctl.experiments.simulate import run_lockstep, with_overrides
from hilctl.experiments.stopping import StopSignals
from hilctl.experiments.study.outputs import write_outputs
from hilctl.experiments.study.patients import patient_scenario, patient_seed
from hilctl.experiments.study.schema import BASELINE, ORACLE, Arm, Study


def run_one(scenario: dict[str, Any], strategy: str, controller: str, seed: int) -> dict[str, Any]:
    """One lockstep insertion of a patient: the figures a row needs. Runs on a worker."""
    # In-process lockstep whatever the scenario's [can] says (a daemon's udp_multicast).
    cfg = with_overrides(
        parse_config(scenario), loop={"strategy": strategy}, can={"interface": "virtual"}
    )
    result = run_lockstep(cfg, controller, seed)
    out = result.figures
    seeds = out.get("seed_errors_mm") or []
    assert result.loop is not None  # a lockstep run always has its loop
    return {
        **_limits(cfg, result.loop),
        "final_tip_mm": out["tip_deflection_final_mm"],
        "seed_error_mean_mm": float(np.mean(seeds)) if seeds else math.nan,
        "path_rms_mm": out["tip_path_rms_mm"],
        "force_overshoot_pct": out["force_overshoot_pct"],
        "force_overshoot_jump_pct": out["force_overshoot_jump_pct"],
        "force_settling_ms": out["force_settling_ms"],
        "force_iae_n_s": out["force_iae_n_s"],
        "command_tv_mm": out["command_total_variation"],
        "force_reference_tv_n": out["force_reference_tv_n"],
        "state": out["state"],
        "stop_reason": out["stop_reason"],
    }


def run_oracle(scenario: dict[str, Any], seed: int) -> dict[str, Any]:
    """One patient's oracle (:mod:`hilctl.experiments.oracle`): its row. Runs on a worker."""
    from hilctl.experiments.oracle import find_oracle  # lazy: a worker's first oracle loads it

    found = find_oracle(parse_config(scenario), seed).as_dict()
    variants = found["variants"]
    return {
        "final_tip_oracle_mm": found["final_tip_oracle_mm"],
        "final_tip_none_oracle_mm": found["final_tip_none_mm"],
        "final_tip_oracle_1p5x_mm": variants["force_limit_1p5x"]["final_tip_oracle_mm"],
        "final_tip_oracle_full_depth_mm": variants["full_depth"]["final_tip_oracle_mm"],
        "force_reference_tv_n": found["force_reference_tv_n"],
        "oracle_converged": found["converged"],
        "state": "done",
        "stop_reason": "",
    }


def _limits(cfg: Any, loop: ControlLoop) -> dict[str, float]:
    """What limits a run, measured (docs/results.md): how much of the insertion before d_l2
    the force reference sat at the replan's bound; the tip estimate's error (what the loop
    could observe); and the last replan's prediction of the final tip (against the truth:
    the model's error)."""
    rec = loop.recorder
    depth, ref = rec.column("depth_mm"), rec.column("force_reference_n")
    est, true = rec.column("tip_estimate_mm"), rec.column("tip_true_mm")
    before = depth < cfg.plan.force_stop_depth_mm
    pipe = loop.pipeline
    fixed = cfg.loop.replan_force_fraction * cfg.plan.max_force_n
    bound = pipe.replanner.bound_n if pipe else fixed  # the last replan's
    at_bound = np.abs(ref[before]) >= 0.98 * bound
    err = est - true
    err = err[np.isfinite(err)]
    return {
        "force_at_bound_pct": float(100.0 * at_bound.mean()) if at_bound.size else math.nan,
        "tip_estimate_rms_error_mm": float(np.sqrt(np.mean(err**2))) if err.size else math.nan,
        "final_tip_predicted_mm": pipe.replanner.predicted_final_mm if pipe else math.nan,
    }


def run_study(
    study: Study,
    out_root: Path | None = None,
    resume: Path | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> Path:
    """Run (or continue) the study; returns its directory. SIGINT or SIGTERM: the runs
    under way are cancelled, what finished is kept, SessionInterrupted is raised."""
    if resume is not None:
        root = resume
        if not (root / "study.json").exists():
            raise HilctlError(f"{root}: not a study directory (no study.json)")
    client, cluster = connect(scheduler, workers)
    try:
        return _run(study, resume, out_root, client, progress)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _run(
    study: Study,
    resume: Path | None,
    out_root: Path | None,
    client: Any,
    progress: Callable[[int, int, float], None] | None,
) -> Path:
    if resume is not None:
        root = resume
    else:
        stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
        base = out_root if out_root is not None else study.path.parent / "runs"
        root = base / f"{slug(study.file.study.name, 'study')}-{stamp}"
        (root / "patients").mkdir(parents=True)
        (root / "study.json").write_text(study.file.model_dump_json(indent=1), encoding="utf-8")
    done = _read_runs(root / "runs.jsonl")
    none = Arm(name=BASELINE, strategy="replan", controller=BASELINE)
    arms = [none, *study.file.arms]
    if study.file.study.oracle:
        arms.append(Arm(name=ORACLE))
    todo = []
    for patient in range(study.file.study.patients):
        path = root / "patients" / f"{patient:04d}.toml"
        scenario = patient_scenario(study, patient)
        if not path.exists():
            _write_toml(path, scenario)
        for arm in arms:
            if (patient, arm.name) not in done:
                todo.append((patient, arm, scenario))
    total = study.file.study.patients * len(arms)
    t0 = time.perf_counter()
    n_workers = len(client.scheduler_info().get("workers", {}))
    finished = len(done)
    with StopSignals() as stop, (root / "runs.jsonl").open("a", encoding="utf-8") as log:
        futures = {}
        for patient, arm, scenario in todo:
            seed = patient_seed(study.file.study.seed, patient)
            if arm.name == ORACLE:
                future = client.submit(run_oracle, scenario, seed, pure=False)
            else:
                future = client.submit(
                    run_one,
                    arm.with_overrides(scenario),
                    arm.strategy,
                    arm.controller,
                    seed,
                    pure=False,
                )
            futures[future] = (patient, arm.name)
        for future in as_completed(futures):
            patient, name = futures[future]
            if stop.reason:
                break
            try:
                result = future.result()
            except Exception as err:  # a worker lost, a bug: counted, the study goes on
                result = _failed(f"{type(err).__name__}: {err}")
            row = {"patient": patient, "arm": name, **result}
            if row["state"] != "error":  # a lost run is not kept: --resume runs it again
                log.write(json.dumps(row) + "\n")
                log.flush()
            done[(patient, name)] = row
            finished += 1
            if progress is not None:
                progress(finished, total, time.perf_counter() - t0)
        if stop.reason:
            for f in futures:
                f.cancel()
    wall = time.perf_counter() - t0
    write_outputs(study, root, done, n_workers, wall, len(todo) - (total - finished))
    if stop.reason:
        raise SessionInterrupted(f"{stop.reason}: resume with --resume {root}")
    return root


def connect(scheduler: str | None, workers: int | None) -> tuple[Any, Any]:
    """(client, local cluster or None): the scheduler at ``scheduler`` (with at least one
    worker), else an in-process cluster of ``workers`` processes (default: one per core) on
    127.0.0.1. HilctlError (one line) when the scheduler cannot be reached or has no
    worker, rather than a wait without end."""
    if scheduler:
        _probe(scheduler)
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as err:
            raise HilctlError(f"cannot reach the dask scheduler at {scheduler}: {err}") from None
        try:
            client.wait_for_workers(1, timeout=60)
        except TimeoutError:
            client.close()
            raise HilctlError(f"the dask scheduler at {scheduler} has no worker") from None
        return client, None
    cluster = LocalCluster(
        n_workers=workers or _cores(),
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    )
    return Client(cluster), cluster


def _probe(address: str) -> None:
    """A TCP connect to the scheduler first: nothing listening is one line at once (and no
    client left half made)."""
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    if parts.scheme not in ("tcp", "tls") or not parts.hostname or not parts.port:
        raise HilctlError(f"{address!r}: a scheduler address is tcp://HOST:PORT")
    try:
        socket.create_connection((parts.hostname, parts.port), timeout=5.0).close()
    except OSError as err:
        raise HilctlError(
            f"cannot reach the dask scheduler at {address}: {err.strerror or err}"
        ) from None


def _failed(why: str) -> dict[str, Any]:
    """The row of a run that raised instead of returning (its figures NaN)."""
    nan = math.nan
    return {
        "final_tip_mm": nan,
        "seed_error_mean_mm": nan,
        "path_rms_mm": nan,
        "force_overshoot_pct": nan,
        "force_overshoot_jump_pct": nan,
        "force_settling_ms": nan,
        "force_iae_n_s": nan,
        "command_tv_mm": nan,
        "force_reference_tv_n": nan,
        "state": "error",
        "stop_reason": why,
        "force_at_bound_pct": nan,
        "tip_estimate_rms_error_mm": nan,
        "final_tip_predicted_mm": nan,
    }


def _cores() -> int:
    return max(1, len(os.sched_getaffinity(0)))


def _read_runs(path: Path) -> dict[tuple[int, str], dict[str, Any]]:
    out: dict[tuple[int, str], dict[str, Any]] = {}
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut short by a kill: that run runs again
        out[(int(row["patient"]), str(row["arm"]))] = row
    return out


def _write_toml(path: Path, data: dict[str, Any]) -> None:
    def drop_none(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: drop_none(x) for k, x in v.items() if x is not None}
        return v

    path.write_text(tomli_w.dumps(drop_none(data)), encoding="utf-8")
