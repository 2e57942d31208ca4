"""``hilctl study run STUDY.toml``: Monte-Carlo over virtual patients, on Dask.

A study draws each patient's scenario from distributions over dotted keys of a scenario
file (``"plant.stiffness_n_per_mm2"``), reproducible from (study seed, patient index), and
runs every arm on it, beside ``none`` (the patient's own baseline for the reduction). Each
(patient, arm) is one lockstep insertion (:func:`hilctl.experiments.simulate.simulate`) on
a Dask worker: an in-process local cluster by default, or an existing scheduler (the lab's
cluster, or SLURM through dask-jobqueue).

Output ``OUT/<name>-<UTC time>/``: ``runs.jsonl`` (each finished run as it lands: what
``--resume`` continues from), ``results.csv``, ``summary.json``, ``report.md`` with its
plots, and ``patients/NNNN.toml``, the resolved scenario of every patient.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hilctl.config import (
    CONTROLLER_NAMES,
    ControllerName,
    Strategy,
    describe_error,
    first_error,
    read_toml,
)
from hilctl.errors import ConfigError, HilctlError, SessionInterrupted

#: The baseline every patient runs, for the reduction.
BASELINE = "none"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Uniform(_Model):
    kind: Literal["uniform"]
    low: float
    high: float

    @model_validator(mode="after")
    def _ordered(self) -> Uniform:
        if not self.low < self.high:
            raise ValueError(f"low ({self.low:g}) must be below high ({self.high:g})")
        return self

    def draw(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.low, self.high))


class Normal(_Model):
    kind: Literal["normal"]
    mean: float
    sd: float = Field(gt=0)
    low: float | None = None  # truncation, either side optional
    high: float | None = None

    @property
    def bounds(self) -> tuple[float, float]:
        lo = -math.inf if self.low is None else self.low
        return lo, math.inf if self.high is None else self.high

    @model_validator(mode="after")
    def _ordered(self) -> Normal:
        lo, hi = self.bounds
        if not lo < hi:
            raise ValueError(f"low ({lo:g}) must be below high ({hi:g})")
        if not lo <= self.mean <= hi:
            raise ValueError(f"mean ({self.mean:g}) must lie in [low, high]")
        return self

    def draw(self, rng: np.random.Generator) -> float:
        """Truncated to [low, high] by redrawing (the mean lies inside, so this ends)."""
        lo, hi = self.bounds
        for _ in range(10_000):
            x = float(rng.normal(self.mean, self.sd))
            if lo <= x <= hi:
                return x
        return float(np.clip(self.mean, lo, hi))


class LogNormal(_Model):
    kind: Literal["lognormal"]
    median: float = Field(gt=0)
    sigma: float = Field(ge=0)

    def draw(self, rng: np.random.Generator) -> float:
        return float(self.median * math.exp(self.sigma * rng.normal()))


class Choice(_Model):
    kind: Literal["choice"]
    values: list[Any] = Field(min_length=1)

    def draw(self, rng: np.random.Generator) -> Any:
        return self.values[int(rng.integers(len(self.values)))]


Distribution = Annotated[Uniform | Normal | LogNormal | Choice, Field(discriminator="kind")]


class StudySection(_Model):
    name: str = Field(min_length=1)
    scenario: str = "../nominal.toml"
    patients: int = Field(ge=1, le=100_000)
    seed: int = 1


class Arm(_Model):
    name: str = Field(min_length=1)
    strategy: Strategy = "replan"
    controller: ControllerName = "rl-apid"


class StudyFile(_Model):
    study: StudySection
    arms: list[Arm] = Field(min_length=1)
    distributions: dict[str, Distribution] = Field(default_factory=dict)


@dataclass(frozen=True)
class Study:
    """A loaded study: the file, where it is, and its scenario resolved (every default)."""

    path: Path
    file: StudyFile
    scenario: dict[str, Any]

    @property
    def keys(self) -> list[str]:
        return list(self.file.distributions)


# ------------------------------------------------------------------ loading


def load_study(path: str | Path) -> Study:
    """The study file and its scenario; ConfigError (one line, naming the key) on any
    problem, a bad distribution included."""
    from firmware_sim.config import load_scenario, resolved_dump

    p = Path(path)
    data = read_toml(p)
    try:
        file = StudyFile.model_validate(data)
    except ValidationError as err:
        e = first_error(err.errors())
        key, msg = describe_error(e, StudyFile)
        loc = e.get("loc", ())
        if len(loc) >= 2 and loc[0] == "distributions":  # the key has dots: quote it
            rest = [str(x) for x in loc[3:]]
            key = f'distributions."{loc[1]}"' + "".join(f".{x}" for x in rest)
            msg = msg.removeprefix("Value error, ")
        raise ConfigError(f"{p}: {key}: {msg}") from None
    names = [a.name for a in file.arms]
    if len(set(names)) != len(names) or BASELINE in names:
        raise ConfigError(f"{p}: arms: names must be unique and not {BASELINE!r}")
    cfg, _ = load_scenario((p.parent / file.study.scenario).resolve())
    study = Study(p, file, resolved_dump(cfg))
    for key in study.keys:
        section, _, name = key.partition(".")
        known = study.scenario.get(section)
        if not isinstance(known, dict) or name not in known or "." in name:
            raise ConfigError(
                f'{p}: distributions."{key}": not a key of the scenario (section.key, '
                "e.g. plant.stiffness_n_per_mm2)"
            )
    for key, dist in file.distributions.items():  # each value a scenario can take
        for value in _extremes(dist):
            try:
                _patient_config(study, {key: value})
            except ConfigError as err:
                why = str(err).split(": ", 2)[-1]
                raise ConfigError(f'{p}: distributions."{key}": {value!r} gives: {why}') from None
    return study


def _extremes(dist: Any) -> list[Any]:
    if isinstance(dist, Uniform):
        return [dist.low, dist.high]
    if isinstance(dist, Normal):
        return [v for v in (dist.low, dist.mean, dist.high) if v is not None]
    if isinstance(dist, LogNormal):
        return [dist.median]
    return list(dist.values)


# ------------------------------------------------------------------ patients


def patient_seed(study_seed: int, patient: int) -> int:
    """The simulation seed of a patient: its plant's bevel noise, FBG noise and needle."""
    return study_seed * 100_000 + patient


def draw_patient(study: Study, patient: int) -> dict[str, Any]:
    """The drawn value of every distribution key for ``patient`` (its own stream)."""
    rng = np.random.default_rng([study.file.study.seed, patient])
    return {key: dist.draw(rng) for key, dist in study.file.distributions.items()}


def _patient_config(study: Study, values: dict[str, Any]) -> dict[str, Any]:
    """The scenario with ``values`` at their dotted keys, validated by both sides; the
    resolved dict (JSON types)."""
    from firmware_sim.config import resolved_dump, sim_config
    from hilctl.config import parse_config

    data = {k: dict(v) if isinstance(v, dict) else v for k, v in study.scenario.items()}
    for key, value in values.items():
        section, _, name = key.partition(".")
        data[section][name] = value
    cfg = parse_config(data, str(study.path))
    sim_config(cfg, str(study.path))
    return resolved_dump(cfg)


def patient_scenario(study: Study, patient: int) -> dict[str, Any]:
    return _patient_config(study, draw_patient(study, patient))


# ------------------------------------------------------------------ one run (on a worker)


def run_one(scenario: dict[str, Any], strategy: str, controller: str, seed: int) -> dict[str, Any]:
    """One lockstep insertion of a patient: the figures a row needs. Runs on a worker."""
    from hilctl.config import parse_config
    from hilctl.experiments.simulate import simulate, with_overrides

    # In-process lockstep whatever the scenario's [can] says (a daemon's udp_multicast).
    cfg = with_overrides(
        parse_config(scenario), loop={"strategy": strategy}, can={"interface": "virtual"}
    )
    keep: dict[str, Any] = {}
    out = simulate(cfg, controller, seed, keep=keep)
    seeds = out.get("seed_errors_mm") or []
    return {
        **_limits(cfg, keep["loop"]),
        "final_tip_mm": out["tip_deflection_final_mm"],
        "seed_error_mean_mm": float(np.mean(seeds)) if seeds else math.nan,
        "path_rms_mm": out["tip_path_rms_mm"],
        "force_overshoot_pct": out["force_overshoot_pct"],
        "command_tv_mm": out["command_total_variation"],
        "state": out["state"],
        "stop_reason": out["stop_reason"],
    }


def _limits(cfg: Any, loop: Any) -> dict[str, float]:
    """What limits a run, measured (docs/results.md): how much of the insertion before d_l2
    the force reference sat at the replan's bound; the tip estimate's error (what the loop
    could observe); and the last replan's prediction of the final tip (against the truth:
    the model's error)."""
    rec = loop.recorder
    depth, ref = rec.column("depth_mm"), rec.column("force_reference_n")
    est, true = rec.column("tip_estimate_mm"), rec.column("tip_true_mm")
    before = depth < cfg.plan.force_stop_depth_mm
    bound = cfg.loop.replan_force_fraction * cfg.plan.max_force_n
    at_bound = np.abs(ref[before]) >= 0.98 * bound
    err = est - true
    err = err[np.isfinite(err)]
    pipe = loop.pipeline
    return {
        "force_at_bound_pct": float(100.0 * at_bound.mean()) if at_bound.size else math.nan,
        "tip_estimate_rms_error_mm": float(np.sqrt(np.mean(err**2))) if err.size else math.nan,
        "final_tip_predicted_mm": pipe.replanner.predicted_final_mm if pipe else math.nan,
    }


# ------------------------------------------------------------------ the study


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
    from dask.distributed import as_completed

    if resume is not None:
        root = resume
    else:
        stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
        base = out_root if out_root is not None else study.path.parent / "runs"
        root = base / f"{_slug(study.file.study.name)}-{stamp}"
        (root / "patients").mkdir(parents=True)
        (root / "study.json").write_text(study.file.model_dump_json(indent=1), encoding="utf-8")
    done = _read_runs(root / "runs.jsonl")
    arms = [(BASELINE, "replan", BASELINE)] + [
        (a.name, a.strategy, a.controller) for a in study.file.arms
    ]
    todo = []
    for patient in range(study.file.study.patients):
        path = root / "patients" / f"{patient:04d}.toml"
        scenario = patient_scenario(study, patient)
        if not path.exists():
            _write_toml(path, scenario)
        for arm, strategy, controller in arms:
            if (patient, arm) not in done:
                todo.append((patient, arm, strategy, controller, scenario))
    total = study.file.study.patients * len(arms)
    stop = _StopFlag()
    t0 = time.perf_counter()
    n_workers = len(client.scheduler_info().get("workers", {}))
    finished = len(done)
    with stop.installed(), (root / "runs.jsonl").open("a", encoding="utf-8") as log:
        futures = {
            client.submit(
                run_one,
                scenario,
                strategy,
                controller,
                patient_seed(study.file.study.seed, patient),
                pure=False,
            ): (patient, arm)
            for patient, arm, strategy, controller, scenario in todo
        }
        for future in as_completed(futures):
            patient, arm = futures[future]
            if stop.reason:
                break
            try:
                result = future.result()
            except Exception as err:  # a worker lost, a bug: counted, the study goes on
                result = _failed(f"{type(err).__name__}: {err}")
            row = {"patient": patient, "arm": arm, **result}
            if row["state"] != "error":  # a lost run is not kept: --resume runs it again
                log.write(json.dumps(row) + "\n")
                log.flush()
            done[(patient, arm)] = row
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
    from dask.distributed import Client, LocalCluster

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
    import socket
    from urllib.parse import urlsplit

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
        "command_tv_mm": nan,
        "state": "error",
        "stop_reason": why,
        "force_at_bound_pct": nan,
        "tip_estimate_rms_error_mm": nan,
        "final_tip_predicted_mm": nan,
    }


def _cores() -> int:
    import os

    return max(1, len(os.sched_getaffinity(0)))


class _StopFlag:
    """SIGINT/SIGTERM as a flag, checked between finished runs."""

    reason = ""

    def installed(self) -> Any:
        from hilctl.experiments.stopping import on_stop_signals

        def stop(signum: int) -> None:
            self.reason = signal.Signals(signum).name

        return on_stop_signals(stop)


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


def _slug(text: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower() or "study"


def _write_toml(path: Path, data: dict[str, Any]) -> None:
    import tomli_w

    def drop_none(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: drop_none(x) for k, x in v.items() if x is not None}
        return v

    path.write_text(tomli_w.dumps(drop_none(data)), encoding="utf-8")


# ------------------------------------------------------------------ outputs


CSV_TAIL = (
    "final_tip_mm",
    "final_tip_none_mm",
    "reduction_pct",
    "seed_error_mean_mm",
    "path_rms_mm",
    "force_overshoot_pct",
    "command_tv_mm",
    "state",
    "stop_reason",
    "force_at_bound_pct",
    "tip_estimate_rms_error_mm",
    "final_tip_predicted_mm",
)


def rows(study: Study, done: dict[tuple[int, str], dict[str, Any]]) -> list[dict[str, Any]]:
    """results.csv's rows, patient by patient, the baseline first; reduction against the
    patient's own baseline."""
    arms = {BASELINE: ("replan", BASELINE)} | {
        a.name: (a.strategy, a.controller) for a in study.file.arms
    }
    out = []
    for patient in range(study.file.study.patients):
        drawn = draw_patient(study, patient)
        none = done.get((patient, BASELINE), {}).get("final_tip_mm", math.nan)
        for arm, (strategy, controller) in arms.items():
            run = done.get((patient, arm))
            if run is None:
                continue
            tip = run["final_tip_mm"]
            red = 100.0 * (1.0 - abs(tip) / abs(none)) if none and math.isfinite(none) else math.nan
            out.append(
                {
                    "patient": patient,
                    "arm": arm,
                    "strategy": strategy,
                    "controller": controller,
                    **drawn,
                    "final_tip_mm": tip,
                    "final_tip_none_mm": none,
                    "reduction_pct": red,
                    **{k: run[k] for k in CSV_TAIL[3:]},
                }
            )
    return out


def write_outputs(
    study: Study,
    root: Path,
    done: dict[tuple[int, str], dict[str, Any]],
    workers: int,
    wall_s: float,
    runs_now: int,
) -> dict[str, Any]:
    """results.csv, summary.json and report.md (with its plots) from the finished runs."""
    import csv

    table = rows(study, done)
    columns = ["patient", "arm", "strategy", "controller", *study.keys, *CSV_TAIL]
    with (root / "results.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in table:
            w.writerow(
                {k: json.dumps(v) if isinstance(v, list | dict) else v for k, v in r.items()}
            )
    summary = _summary(study, table, workers, wall_s, runs_now)
    (root / "summary.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    from hilctl.experiments.study_report import write_study_report

    write_study_report(study, root, table, summary)
    return summary


def _cell(value: Any) -> Any:
    """A CSV cell: a drawn list or table (a choice of layers) as JSON."""
    return json.dumps(value) if isinstance(value, list | dict) else value


def _pct(values: list[float], q: float) -> float | None:
    v = [x for x in values if isinstance(x, int | float) and math.isfinite(x)]
    return float(np.percentile(v, q)) if v else None


def _fraction(values: list[float], test: Callable[[float], bool]) -> float | None:
    v = [x for x in values if isinstance(x, int | float) and math.isfinite(x)]
    return float(np.mean([test(x) for x in v])) if v else None


def _summary(
    study: Study, table: list[dict[str, Any]], workers: int, wall_s: float, runs_now: int
) -> dict[str, Any]:
    def arm_summary(name: str, strategy: str, controller: str) -> dict[str, Any]:
        rs = [r for r in table if r["arm"] == name]
        complete = [r for r in rs if r["state"] == "done"]
        red = [r["reduction_pct"] for r in complete]
        seeds = [r["seed_error_mean_mm"] for r in complete]
        path = [r["path_rms_mm"] for r in complete]
        return {
            "name": name,
            "strategy": strategy,
            "controller": controller,
            "runs_complete": len(complete),
            "reduction_pct_p5": _pct(red, 5),
            "reduction_pct_p50": _pct(red, 50),
            "fraction_reduction_ge_90": _fraction(red, lambda x: x >= 90.0),
            "seed_error_mean_mm_p50": _pct(seeds, 50),
            "seed_error_mean_mm_p95": _pct(seeds, 95),
            "fraction_seed_error_le_1": _fraction(seeds, lambda x: x <= 1.0),
            "path_rms_mm_p50": _pct(path, 50),
            "path_rms_mm_p95": _pct(path, 95),
            "force_overshoot_pct_p50": _pct([r["force_overshoot_pct"] for r in complete], 50),
            "command_tv_mm_p50": _pct([r["command_tv_mm"] for r in complete], 50),
        }

    return {
        "patients": study.file.study.patients,
        "workers": workers,
        "wall_s": wall_s,
        "patient_runs_per_min": runs_now / wall_s * 60.0 if wall_s > 0 and runs_now else None,
        "arms": [arm_summary(a.name, a.strategy, a.controller) for a in study.file.arms],
        "baseline": arm_summary(BASELINE, "replan", BASELINE),
    }


__all__ = [
    "CONTROLLER_NAMES",
    "Study",
    "draw_patient",
    "load_study",
    "patient_scenario",
    "patient_seed",
    "run_one",
    "run_study",
]
