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
from firmware_sim.fbg_emulator import EmulatorParams
from firmware_sim.needle_fe import LayeredTissue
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
        drive=DriveParams(**cfg.drive.model_dump()),
        fbg=fbg,
    )
