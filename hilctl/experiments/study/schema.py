"""A study file's schema: the study, its arms and the distributions its patients are drawn
from (keys are dotted paths of the scenario file, ``"plant.stiffness_n_per_mm2"``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from hilctl.config import ControllerName, Strategy

#: The baseline every patient runs, for the reduction.
BASELINE = "none"
#: The pseudo-arm of each patient's oracle (runs.jsonl): not a run of the loop.
ORACLE = "oracle"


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
    scenario: str = "../scenarios/nominal.toml"
    patients: int = Field(ge=1, le=100_000)
    seed: int = 1
    #: Every patient's physical limit too (``hilctl oracle``): the efficiency columns.
    oracle: bool = True


class Arm(_Model):
    name: str = Field(min_length=1)
    strategy: Strategy = "replan"
    controller: ControllerName = "rl-apid"
    #: Scenario keys this arm sets for every patient (dotted, as the distributions'), e.g.
    #: ``{ "plan.force_fraction" = 0.7 }``: the loop's own settings, not the patient's.
    overrides: dict[str, float | int | bool | str] = Field(default_factory=dict)

    def with_overrides(self, scenario: dict[str, Any]) -> dict[str, Any]:
        """``scenario`` (a resolved patient) with this arm's keys set."""
        out = {k: dict(v) if isinstance(v, dict) else v for k, v in scenario.items()}
        for key, value in self.overrides.items():
            section, _, name = key.partition(".")
            out[section][name] = value
        return out

    def described(self) -> str:
        """The overrides as a reader sets them in the patient's file ("" without)."""
        return ", ".join(f"{k} = {v!r}" for k, v in self.overrides.items())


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
