"""The end effector's truth from a scenario file: the plant's parameters from its own
``[plant]`` and ``[scenario]`` sections (firmware_sim/config.py) and the shared
``[needle]``, ``[geometry]`` and ``[drive]``.

firmware_sim reads the shared sections (the needle, the geometry, the drive the controller
is tuned for, the FBG layout) from hilctl's config models and the simulator's truth from
its own; hilctl's product never imports this module, only the harness does
(``hilctl.experiments.simulate``).
"""

from __future__ import annotations

import math

from firmware_sim.config import SimConfig, sim_config
from firmware_sim.drive import DriveParams
from firmware_sim.fbg_emulator import EmulatorParams, FbgErrors
from firmware_sim.needle_fe import LayeredTissue, TissueLaw
from firmware_sim.plant import PlantParams
from hilctl.config import HilctlConfig


def plant_params(cfg: HilctlConfig, sim: SimConfig | None = None) -> PlantParams:
    """The plant of ``cfg``; ``sim`` is its simulator sections, validated here if not given."""
    sim = sim if sim is not None else sim_config(cfg)
    p, sc = sim.plant, sim.scenario
    l0 = cfg.geometry.guide_to_tissue_mm
    if p.layers:
        layers = tuple((x.thickness_mm, x.stiffness_n_per_mm2) for x in p.layers)
        layers = (*layers[:-1], (math.inf, layers[-1][1]))
    else:
        layers = ((math.inf, p.stiffness_n_per_mm2),)
    tissue = LayeredTissue(l0, layers, heterogeneity=p.heterogeneity)
    fbg = EmulatorParams(
        noise_pm=sc.fbg_noise_pm,
        drift_k=sc.fbg_drift_k,
        drift_duration_s=sc.fbg_drift_duration_s,
        drop_rate=sc.fbg_drop_rate,
        late_rate=sc.fbg_late_rate,
        nan_rate=sc.fbg_nan_rate,
    )
    d = cfg.drive
    drive = DriveParams(
        **{
            **d.model_dump(),
            "time_constant_ms": d.time_constant_ms * p.drive_time_constant_factor,
            "dead_time_ms": d.dead_time_ms * p.drive_dead_time_factor,
            "contact_stiffness_n_per_mm": d.contact_stiffness_n_per_mm * p.contact_stiffness_factor,
        },
        load_cell_gain_error=p.load_cell_gain_error,
        load_cell_drift_n_per_s=p.load_cell_drift_n_per_s,
        force_limit_n=p.drive_force_limit_n,
    )
    n = cfg.needle
    tube_mm2 = math.pi / 4.0 * (n.outer_diameter_mm**2 - n.inner_diameter_mm**2)
    return PlantParams(
        flexural_rigidity_n_mm2=cfg.needle.flexural_rigidity_n_mm2,
        guide_to_tissue_mm=l0,
        guide_to_force_mm=cfg.geometry.guide_to_force_mm,
        tissue=tissue,
        cutting_force_n=p.cutting_force_n,
        cutting_force_variation=sc.cutting_force_variation,
        cutting_force_noise_n=sc.cutting_force_noise_n,
        max_depth_mm=cfg.needle.length_mm - l0,
        fe_step_mm=sc.fe_step_mm,
        tick_s=1.0 / cfg.drive.tick_hz,
        drive=drive,
        fbg=fbg,
        law=TissueLaw(p.stiffening_mm, p.relaxation_fraction, p.relaxation_time_s),
        axial_friction_n_per_mm=p.axial_friction_n_per_mm,
        axial_rigidity_n=n.youngs_modulus_mpa * tube_mm2,
        fbg_errors=FbgErrors(
            p.fbg_position_error_sd_mm,
            p.fbg_angle_error_sd_deg,
            p.fbg_gain_error_sd,
            p.fbg_temperature_gradient_k,
        ),
    )


#: The [plant] factors that set the true drive against the [drive] the controller is tuned
#: for, and the [drive] key each multiplies.
DRIVE_FACTORS = {
    "drive_time_constant_factor": "time_constant_ms",
    "drive_dead_time_factor": "dead_time_ms",
    "contact_stiffness_factor": "contact_stiffness_n_per_mm",
}


def with_model_drive(cfg: HilctlConfig, drive: dict[str, float]) -> HilctlConfig:
    """``cfg`` with the controller's ``[drive]`` keys set to ``drive`` (an identified drive)
    and the simulator's true drive as it was: the [plant] factors are rescaled so that
    factor × [drive] is unchanged."""
    plant = dict(cfg.plant)
    for factor, key in DRIVE_FACTORS.items():
        if key in drive:
            truth = getattr(cfg.drive, key) * float(plant.get(factor, 1.0))
            if drive[key] <= 0:
                raise ValueError(f"[drive] {key} = {drive[key]}: no factor keeps the truth")
            plant[factor] = truth / drive[key]
    return cfg.model_copy(update={"drive": cfg.drive.model_copy(update=drive), "plant": plant})
