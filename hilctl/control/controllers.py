"""Build force controllers from config: the one registry (style.md §2).

The PID baseline is tuned by SIMC on the nominal drive's first-order-plus-dead-time model:
gain = contact stiffness in series with the needle's cantilever compliance at c2
(c2³/3EI), time constant = the drive's, dead time = the drive's + one sample (the command
computed in one cycle acts in the next).
"""

from __future__ import annotations

from collections.abc import Callable

from hilctl.config import CONTROLLER_NAMES, HilctlConfig
from hilctl.core.drive_excitation import Excitation, ExcitationParams
from hilctl.core.pid import (
    CommandLimits,
    Feedforward,
    Fopdt,
    ForceController,
    NoCorrection,
    PositionalPid,
    VelocityPid,
    simc_gains,
)
from hilctl.core.rl_apid import RlApid, RlApidParams
from hilctl.errors import ConfigError


def needle_compliance_at_c2_mm_per_n(cfg: HilctlConfig) -> float:
    c2 = cfg.geometry.guide_to_force_mm
    return c2**3 / (3.0 * cfg.needle.flexural_rigidity_n_mm2)


def nominal_drive_model(cfg: HilctlConfig) -> Fopdt:
    d = cfg.drive
    kc = d.contact_stiffness_n_per_mm
    gain = kc / (1.0 + kc * needle_compliance_at_c2_mm_per_n(cfg))
    return Fopdt(gain, d.time_constant_ms / 1000.0, d.dead_time_ms / 1000.0 + 1.0 / d.tick_hz)


def command_limits(cfg: HilctlConfig) -> CommandLimits:
    c = cfg.controller
    return CommandLimits(c.command_limit_mm, c.command_rate_mm_s, 1.0 / cfg.drive.tick_hz)


def rl_apid_params(cfg: HilctlConfig) -> RlApidParams:
    return RlApidParams(**cfg.rl_apid.model_dump())


#: The drive identification's "controller": its excitation (hilctl.core.drive_excitation),
#: which a drive-identify session runs; not a name a session's groups may give.
EXCITATION = Excitation.name


def excitation(cfg: HilctlConfig) -> Excitation:
    """The drive identification's excitation for ``cfg`` (its probe sized at the nominal
    drive's gain)."""
    return Excitation(
        ExcitationParams(**cfg.drive_identification.model_dump()),
        nominal_drive_model(cfg).gain_n_per_mm,
        cfg.drive.max_speed_mm_s,
        cfg.drive.travel_mm,
        1.0 / cfg.drive.tick_hz,
    )


def make_controller(cfg: HilctlConfig, name: str | None = None) -> ForceController:
    """The controller called ``name`` (default: ``[controller] name``), or the drive
    identification's excitation (:data:`EXCITATION`)."""
    name = name or cfg.controller.name
    model = nominal_drive_model(cfg)
    tau_c = cfg.controller.simc_tau_c_ms
    gains = simc_gains(model, 1.0 / cfg.drive.tick_hz, None if tau_c is None else tau_c / 1e3)
    limits = command_limits(cfg)
    builders: dict[str, Callable[[], ForceController]] = {
        "none": NoCorrection,
        "feedforward": lambda: Feedforward(model.gain_n_per_mm, limits),
        "pid": lambda: VelocityPid(gains, limits),
        "pid-positional": lambda: PositionalPid(gains, limits),
        "rl-apid": lambda: RlApid(rl_apid_params(cfg), gains, limits),
        EXCITATION: lambda: excitation(cfg),
    }
    if name not in builders:
        raise ConfigError(f"unknown controller '{name}' (known: {', '.join(CONTROLLER_NAMES)})")
    return builders[name]()
