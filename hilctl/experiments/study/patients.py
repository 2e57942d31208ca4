"""Loading a study, and drawing its patients: each patient's scenario from the study's
distributions, reproducible from (study seed, patient index), validated by both sides."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from firmware_sim.config import load_scenario, resolved_dump, sim_config
from hilctl.config import describe_error, first_error, parse_config, read_toml
from hilctl.errors import ConfigError
from hilctl.experiments.study.schema import (
    BASELINE,
    Choice,
    LogNormal,
    Normal,
    Study,
    StudyFile,
    Uniform,
)


def load_study(path: str | Path) -> Study:
    """The study file and its scenario; ConfigError (one line, naming the key) on any
    problem, a bad distribution included."""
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
        if not _is_scenario_key(study, key):
            raise ConfigError(
                f'{p}: distributions."{key}": not a key of the scenario (section.key, '
                "e.g. plant.stiffness_n_per_mm2)"
            )
    for arm in file.arms:
        for key in arm.overrides:
            if not _is_scenario_key(study, key):
                raise ConfigError(
                    f'{p}: arms "{arm.name}": overrides."{key}": not a key of the scenario'
                )
        try:
            _patient_config(study, dict(arm.overrides))
        except ConfigError as err:
            why = str(err).split(": ", 2)[-1]
            raise ConfigError(f'{p}: arms "{arm.name}": overrides give: {why}') from None
    for key, dist in file.distributions.items():  # each value a scenario can take
        for value in _extremes(dist):
            try:
                _patient_config(study, {key: value})
            except ConfigError as err:
                why = str(err).split(": ", 2)[-1]
                raise ConfigError(f'{p}: distributions."{key}": {value!r} gives: {why}') from None
    return study


def _is_scenario_key(study: Study, key: str) -> bool:
    """``key`` ("section.key") names a key of the study's resolved scenario."""
    section, _, name = key.partition(".")
    known = study.scenario.get(section)
    return isinstance(known, dict) and name in known and "." not in name


def _extremes(dist: Uniform | Normal | LogNormal | Choice) -> list[Any]:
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
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in study.scenario.items()}
    for key, value in values.items():
        section, _, name = key.partition(".")
        data[section][name] = value
    cfg = parse_config(data, str(study.path))
    sim_config(cfg, str(study.path))
    return resolved_dump(cfg)


def patient_scenario(study: Study, patient: int) -> dict[str, Any]:
    return _patient_config(study, draw_patient(study, patient))
