"""The simulator's own sections of a scenario file: the end effector's truth.

A scenario is one TOML file. hilctl's sections (``hilctl.config``) describe what the
controller believes and does; these describe the world it does not control:

- ``[plant]``: the true tissue (may differ from the model's ``[tissue]``);
- ``[scenario]``: the emulated bevel force, FE step and FBG demodulator behaviour;
- ``[faults]``: what firmware_sim does wrong on purpose (firmware_sim/faults.py);
- ``[end_effector]``: the end effector's own timeouts (its watchdogs).

hilctl carries these sections unread (it only knows their names, so that any other section
is still an error); :func:`sim_config` validates them here, with the same one-line errors.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from hilctl.config import (
    SIMULATOR_SECTIONS,
    HilctlConfig,
    config_from_text,
    load_config,
    validated,
)
from hilctl.errors import ConfigError


class _Section(BaseModel):
    # As hilctl's: a typo is an error, and no float takes inf or NaN.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class LayerConfig(_Section):
    thickness_mm: float = Field(gt=0)
    stiffness_n_per_mm2: float = Field(gt=0)


class PlantConfig(_Section):
    """[plant]: the simulator's truth, which the controller's model does not share
    (docs/design.md, "Physics the model does not have", has each key's equation). Every
    key beyond the first four defaults to off."""

    stiffness_n_per_mm2: float = Field(0.05, gt=0)
    cutting_force_n: float = 0.3
    layers: list[LayerConfig] = Field(default_factory=list)  # from the surface; last: to the end
    heterogeneity: float = Field(0.0, ge=0, lt=1)
    # Tissue: q = K·s(δ)·(δ − f·ε), s = 1 + (δ/δ_s)², dε/dt = (δ − ε)/τ (a standard linear solid)
    stiffening_mm: float = Field(0.0, ge=0)  # δ_s; 0: linear
    relaxation_fraction: float = Field(0.0, ge=0, le=0.9)  # f: the share that relaxes
    relaxation_time_s: float = Field(2.0, gt=0)  # τ
    axial_friction_n_per_mm: float = Field(0.0, ge=0)  # along the inserted length
    # The FBG needle's calibration errors, drawn per needle from the plant's seed.
    fbg_position_error_sd_mm: float = Field(0.0, ge=0)
    fbg_angle_error_sd_deg: float = Field(0.0, ge=0)
    fbg_gain_error_sd: float = Field(0.0, ge=0, lt=0.5)  # relative, per grating
    fbg_temperature_gradient_k: float = Field(0.0, ge=0)  # the largest between fibres
    # The drive and load cell against what the controller is tuned for ([drive]).
    drive_time_constant_factor: float = Field(1.0, gt=0)
    drive_dead_time_factor: float = Field(1.0, ge=0)
    contact_stiffness_factor: float = Field(1.0, gt=0)
    load_cell_gain_error: float = Field(0.0, gt=-0.5, lt=0.5)  # relative
    load_cell_drift_n_per_s: float = 0.0
    drive_force_limit_n: float = Field(0.0, ge=0)  # the drive's own force limit; 0: none


class ScenarioConfig(_Section):
    """[scenario]: the simulated end effector's behaviour beyond [plant]."""

    cutting_force_variation: float = Field(0.1, ge=0, lt=1)
    cutting_force_noise_n: float = Field(0.01, ge=0)
    fe_step_mm: float = Field(0.25, gt=0)
    fbg_noise_pm: float = Field(1.0, ge=0)
    fbg_drift_k: float = 15.0
    fbg_drift_duration_s: float = Field(60.0, ge=0)
    fbg_drop_rate: float = Field(0.0, ge=0, le=1)
    fbg_late_rate: float = Field(0.0, ge=0, le=1)
    fbg_nan_rate: float = Field(0.0, ge=0, le=1)


FaultKind = Literal[
    "none",
    "can_loss",
    "can_delay",
    "bad_crc",
    "repeated_counter",
    "drive_silent",
    "demod_vanish",
    "fbg_nan",
    "fbg_out_of_band",
    "temperature_step",
    "error_frame",
    "error_passive",
    "fbg_sequence_wrap",
    "fbg_clock_back",
]
FAULT_KINDS: tuple[str, ...] = FaultKind.__args__  # type: ignore[attr-defined]


class FaultsConfig(_Section):
    """[faults]: what firmware_sim does wrong on purpose (firmware_sim/faults.py)."""

    kind: FaultKind = "none"
    at_depth_mm: float = Field(1.0, ge=0)  # injected when the stage passes this depth
    rate: float = Field(1.0, ge=0, le=1)  # can_loss: the share of status frames dropped
    delay_ms: float = Field(30.0, ge=0)  # can_delay
    temperature_step_k: float = 15.0  # temperature_step


class EndEffectorConfig(_Section):
    """[end_effector]: the end effector's watchdogs (firmware_sim/node.py)."""

    watchdog_ms: float = Field(20.0, gt=0)  # no valid DriveCommand this long while moving
    heartbeat_timeout_ms: float = Field(300.0, gt=0)  # hilctl's heartbeat silent this long
    dbc: str = ""  # the DBC this end effector was built with ("": the one hilctl ships)


class SimConfig(_Section):
    """The simulator's sections of one scenario file; each defaults to the nominal."""

    plant: PlantConfig = PlantConfig()
    scenario: ScenarioConfig = ScenarioConfig()
    faults: FaultsConfig = FaultsConfig()
    end_effector: EndEffectorConfig = EndEffectorConfig()


def sim_config(cfg: HilctlConfig, source: str = "<config>") -> SimConfig:
    """The simulator's sections of ``cfg`` (carried unread by hilctl), validated; raises
    :class:`ConfigError` with one line, ``SOURCE: section.key: what is wrong``."""
    sim = validated(SimConfig, {name: getattr(cfg, name) for name in SIMULATOR_SECTIONS}, source)
    ee, period = sim.end_effector, cfg.can.heartbeat_period_ms
    if ee.heartbeat_timeout_ms < 2.0 * period:
        raise ConfigError(
            f"{source}: end_effector.heartbeat_timeout_ms: {ee.heartbeat_timeout_ms:g} ms must "
            f"be at least twice can.heartbeat_period_ms ({period:g} ms)"
        )
    return sim


def load_scenario(path: str | Path) -> tuple[HilctlConfig, SimConfig]:
    """A whole scenario file, both sides validated: hilctl's sections, then the simulator's."""
    cfg = load_config(path)
    return cfg, sim_config(cfg, str(path))


def scenario_from_text(text: str, source: str) -> tuple[HilctlConfig, SimConfig]:
    """A scenario's text (what a client sent the daemon), both sides validated; errors name
    ``source`` (its path at the client, never opened here: see ``config_from_text``)."""
    cfg = config_from_text(text, source)
    return cfg, sim_config(cfg, source)


def resolved_dump(cfg: HilctlConfig) -> dict[str, Any]:
    """The whole scenario, both sides, every default included (JSON types): what ``hilctl
    config show`` prints and a run's config.json holds."""
    data = cfg.model_dump(mode="json")
    data.update(sim_config(cfg).model_dump(mode="json"))  # the sections keep their places
    return data


__all__ = [
    "FAULT_KINDS",
    "EndEffectorConfig",
    "FaultsConfig",
    "PlantConfig",
    "ScenarioConfig",
    "SimConfig",
    "load_scenario",
    "resolved_dump",
    "scenario_from_text",
    "sim_config",
]
