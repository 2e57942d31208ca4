"""The config's models: every section of a config file, validated by pydantic (spec §7,
style.md §7).

Every section is a model with ``extra="forbid"`` so that a typo is an error, units are in the
key names, and every key has the documented nominal default of spec §2 (an empty file is the
nominal scenario). The rules that span keys are in :mod:`.checks`, the reading of files in
:mod:`.load`.
"""

from __future__ import annotations

import ipaddress
import itertools
from typing import Any, Literal, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from hilctl.core.fbg import FbgLayout
from hilctl.core.identify import IdentifySettings
from hilctl.core.needle import ForceProfile, NeedleParams, flexural_rigidity_n_mm2

#: The force controllers, by the names configs, sessions and the CLI use.
ControllerName = Literal["none", "feedforward", "pid", "pid-positional", "rl-apid"]
CONTROLLER_NAMES: tuple[str, ...] = get_args(ControllerName)


class _Section(BaseModel):
    # No float key takes inf or NaN (TOML has both): `force_margin_n = inf` would silently
    # turn a safety stop off.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class NeedleConfig(_Section):
    """[needle]: 18G stainless seed-implant needle by default."""

    youngs_modulus_mpa: float = Field(200_000.0, gt=0)
    outer_diameter_mm: float = Field(1.27, gt=0)
    inner_diameter_mm: float = Field(0.84, ge=0)
    length_mm: float = Field(200.0, gt=0)

    @property
    def flexural_rigidity_n_mm2(self) -> float:
        return flexural_rigidity_n_mm2(
            self.youngs_modulus_mpa, self.outer_diameter_mm, self.inner_diameter_mm
        )


class GeometryConfig(_Section):
    """[geometry]: guide at z = 0; l0 = guide to tissue surface, c2 = guide to force point."""

    guide_to_tissue_mm: float = Field(40.0, gt=0)
    guide_to_force_mm: float = Field(20.0, gt=0)


class TissueConfig(_Section):
    """[tissue]: what the controller's model assumes (nominal)."""

    stiffness_n_per_mm2: float = Field(0.05, gt=0)
    cutting_force_n: float = 0.3


class ModelConfig(_Section):
    """[model]: Ritz discretisation."""

    n_modes: int = Field(8, ge=1, le=30)
    step_mm: float = Field(0.5, gt=0)


class InsertionConfig(_Section):
    """[insertion]: final depth and insertion speed."""

    depth_mm: float = Field(80.0, gt=0)
    speed_mm_s: float = Field(5.0, gt=0)


class PlanConfig(_Section):
    """[plan]: preoperative planning (Eq 16–17); τ(z) = desired_offset_mm (straight)."""

    force_stop_depth_mm: float = Field(60.0, gt=0)
    max_force_n: float = Field(4.0, gt=0)
    desired_offset_mm: float = 0.0
    #: The preoperative plan's force bound as a fraction of F_max: the headroom the paper's
    #: strategy has for the lag of the loop (the paper's own plan: 2.8 of 4 N, 0.7).
    force_fraction: float = Field(1.0, gt=0, le=1)

    @property
    def plan_force_limit_n(self) -> float:
        """The bound the preoperative plan's force keeps (F_max · force_fraction)."""
        return self.max_force_n * self.force_fraction


class ForceProfileConfig(_Section):
    """[force_profile]: the step profile ``hilctl model insert`` applies."""

    force_n: float = 0.0
    start_depth_mm: float = Field(0.0, ge=0)
    stop_depth_mm: float = Field(60.0, ge=0)


class SeedsConfig(_Section):
    """[seeds]: planned seed positions along the insertion."""

    depths_mm: list[float] = Field(default_factory=lambda: [16.0, 32.0, 48.0, 64.0, 80.0])
    lateral_mm: float = 0.0


class DriveConfig(_Section):
    """[drive]: the corrective-force linear drive (position mode, firmware_sim/drive.py)."""

    time_constant_ms: float = Field(20.0, gt=0)
    dead_time_ms: float = Field(2.0, ge=0)
    max_speed_mm_s: float = Field(20.0, gt=0)
    travel_mm: float = Field(10.0, gt=0)
    contact_stiffness_n_per_mm: float = Field(5.0, gt=0)
    load_cell_noise_n: float = Field(0.02, ge=0)
    load_cell_offset_n: float = 0.05
    tick_hz: float = Field(1000.0, gt=0)


class DriveIdentificationConfig(_Section):
    """[drive_identification]: ``hilctl drive identify`` (hilctl/core/drive_excitation.py):
    the excitation of the position setpoint, with the stage still, and the force window it
    stays in."""

    force_window_n: float = Field(1.5, gt=0)  # |F − offset| never beyond; well under F_max
    duration_s: float = Field(4.0, gt=0, le=60)  # the pseudo-random part
    bit_ms: float = Field(20.0, gt=0)  # the shortest hold of a pseudo-random level
    speed_fraction: float = Field(0.8, gt=0, le=1)  # setpoint ramps ≤ this × max_speed_mm_s
    seed: int = 7


class ControllerConfig(_Section):
    """[controller]: which force controller and its command limits."""

    name: ControllerName = "rl-apid"
    command_limit_mm: float = Field(10.0, gt=0)
    command_rate_mm_s: float = Field(50.0, gt=0)
    simc_tau_c_ms: float | None = Field(None, gt=0)


class RlApidConfig(_Section):
    """[rl_apid]: RL-APID settings (hilctl/core/rl_apid.py)."""

    nodes: int = Field(5, ge=1, le=64)
    alpha_w: float = Field(0.13, ge=0)
    alpha_v: float = Field(0.35, ge=0)
    alpha_mu: float = Field(0.027, ge=0)
    alpha_sigma: float = Field(0.015, ge=0)
    horizon_ms: float = Field(20.0, gt=0)  # the discount γ = e^(−dt/horizon)
    jacobian_sign: Literal[-1, 1] = 1
    sigma_min: float = Field(0.2, gt=0)
    sigma_max: float = Field(5.0, gt=0)
    sigma_init: float = Field(1.0, gt=0)
    error_scale_n: float = Field(1.0, gt=0)
    # Δy and Δ²y: 5 × Δ²y's load-cell noise (√6 × 0.02 N), so noise alone moves the RBF
    # activations by ~2 % and does not schedule the gains (docs/design.md).
    rate_scale_n: float = Field(0.25, gt=0)
    accel_scale_n: float = Field(0.25, gt=0)
    gain_max_factor: float = Field(2.0, ge=1)
    gain_min_factor: float = Field(0.25, ge=0, le=1)
    # "semi": ∂δ/∂y(t+1) from the reward alone; "paper": Eq 38–40's whole chain rule,
    # γ ∂V(t+1)/∂y(t+1) included (docs/design.md).
    actor_gradient: Literal["paper", "semi"] = "paper"


class FbgConfig(_Section):
    """[fbg]: the sensor needle's gratings (spec §4). Same λ₀ in every fibre at a position
    makes the temperature common mode cancel exactly."""

    fibre_radius_mm: float = Field(0.25, gt=0)
    fibre_angles_deg: list[float] = Field(default_factory=lambda: [0.0, 120.0, 240.0])
    grating_positions_from_tip_mm: list[float] = Field(
        default_factory=lambda: [10.0, 30.0, 50.0, 70.0, 90.0, 110.0]
    )
    center_wavelengths_nm: list[list[float]] = Field(
        default_factory=lambda: [[1530.0, 1535.0, 1540.0, 1545.0, 1550.0, 1555.0]] * 3
    )
    photoelastic_coefficient: float = Field(0.22, ge=0, lt=1)
    temperature_sensitivity_pm_per_k: float = 10.0
    band_nm: float = Field(2.5, gt=0)
    calibration_per_mm: list[list[list[float]]] | None = None
    needle_id: str = ""  # the needle mounted (its serial number): the lab sets it
    calibration_needle_id: str = ""  # the needle the calibration was made for
    calibrated_utc: str = ""  # when (ISO 8601); hilctl fbg calibrate writes both

    def layout(self) -> FbgLayout:
        return FbgLayout(
            self.fibre_radius_mm,
            tuple(self.fibre_angles_deg),
            tuple(self.grating_positions_from_tip_mm),
            np.asarray(self.center_wavelengths_nm, dtype=np.float64),
            self.photoelastic_coefficient,
            self.temperature_sensitivity_pm_per_k,
        )


class DemodulatorConfig(_Section):
    """[demodulator]: which interrogator adapter and how to reach it."""

    kind: Literal["serial", "hyperion", "replay"] = "serial"
    port: str = "/dev/ttyUSB0"
    baud: int = Field(921_600, gt=0)
    host: str = "127.0.0.1"
    tcp_port: int = Field(51972, ge=1, le=65535)
    hyperion_channels: int = Field(4, ge=1, le=64)
    replay_path: str = ""
    replay_rate_hz: float = Field(0.0, ge=0)  # 0: at the recorded timestamps
    frame_rate_hz: float = Field(1000.0, gt=0)  # its acquisition rate: one loop cycle a frame
    timeout_ms: float = Field(100.0, gt=0)


class CanConfig(_Section):
    """[can]: the bus (spec §5). Empty channel: vcan0 / the ff11 group / "hilctl"."""

    interface: Literal["socketcan", "udp_multicast", "virtual"] = "virtual"
    channel: str = ""
    bitrate: int = Field(1_000_000, gt=0)
    udp_port: int = Field(43113, ge=1, le=65535)
    status_timeout_ms: float = Field(20.0, gt=0)
    heartbeat_period_ms: float = Field(100.0, gt=0)  # the daemon's HeartbeatHilctl


class IdentifyConfig(_Section):
    """[identify]: the loop's online estimate of the tissue's K and F_c (core/identify.py)."""

    enabled: bool = True
    window_mm: float = Field(2.0, gt=0)
    step_mm: float = Field(0.5, gt=0)
    stiffness_factors: list[float] = Field(default_factory=lambda: [1.0], min_length=1)
    prior_stiffness_rel: float = Field(0.3, gt=0)
    prior_cutting_force_n: float = Field(0.1, gt=0)
    tip_noise_mm: float = Field(0.03, gt=0)
    start_depth_mm: float = Field(2.0, ge=0)
    memory_mm: float = Field(20.0, gt=0)

    @field_validator("stiffness_factors")
    @classmethod
    def _increasing(cls, v: list[float]) -> list[float]:
        if any(x <= 0 for x in v) or any(b <= a for a, b in itertools.pairwise(v)):
            raise ValueError("must be positive and increasing")
        return v

    def settings(self) -> IdentifySettings:
        return IdentifySettings(
            window_mm=self.window_mm,
            step_mm=self.step_mm,
            stiffness_factors=tuple(self.stiffness_factors),
            prior_stiffness_rel=self.prior_stiffness_rel,
            prior_cutting_force_n=self.prior_cutting_force_n,
            tip_noise_mm=self.tip_noise_mm,
            start_depth_mm=self.start_depth_mm,
            memory_mm=self.memory_mm,
        )


#: How F* is found each cycle (docs/design.md): "replan", a shrinking-horizon MPC every
#: replan_mm on the online tissue estimate, whose prediction is δ_e; "paper", the paper's
#: intraoperative loop (Eq 18–19), δ_e the preoperative plan's tip one look-ahead on.
Strategy = Literal["replan", "paper"]


class LoopConfig(_Section):
    """[loop]: the intraoperative loop and its supervisor (hilctl/control/loop.py)."""

    strategy: Strategy = "replan"
    lookahead_mm: float = Field(0.5, gt=0)
    replan_mm: float = Field(2.0, gt=0)
    replan_step_mm: float = Field(1.0, gt=0)
    replan_force_fraction: float = Field(1.0, gt=0, le=1)
    # "overshoot": the bound less the force's measured run past its reference (Replanner);
    # "fixed": replan_force_fraction × F_max as it is (0.95 was the old fixed margin)
    replan_bound: Literal["overshoot", "fixed"] = "overshoot"
    replan_force_fraction_min: float = Field(0.9, gt=0, le=1)
    overshoot_filter_hz: float = Field(20.0, gt=0)
    overshoot_window_ms: float = Field(100.0, ge=0)  # |reference| not fallen for this long
    replan_regularization_mm2_per_n2: float = Field(1e-3, ge=0)
    replan_segment_mm: float = Field(5.0, gt=0)
    replan_smoothing_mm2_per_n2: float = Field(7.5e-3, ge=0)
    force_reference_slew_n_per_s: float = Field(50.0, gt=0)
    final_tip_weight: float = Field(100.0, ge=0)
    seed_weight: float = Field(1.0, ge=0)
    path_weight_per_mm: float = Field(0.0, ge=0)
    cut_path_spacing_mm: float = Field(0.25, gt=0)
    fbg_silence_cycles: int = Field(10, ge=1)
    overrun_budget_ms: float = Field(20.0, gt=0)  # real time: no FBG frame for this long: stop
    fbg_bad_frames_to_stop: int = Field(1, ge=1)
    force_margin_n: float = Field(1.0, ge=0)
    depth_margin_mm: float = Field(1.0, ge=0)


class OutputConfig(_Section):
    """[output]: the disk a run's files need (hilctl.experiments.session.record). A run
    starts only with ``min_free_mb`` free where it writes, and stops safely when the free
    space falls under it; each session holds ``reserve_mb`` back (a file in its directory),
    given up at such a stop so that the run's last files (meta.json, cycles.csv, the end of
    run.mcap) fit."""

    min_free_mb: float = Field(64.0, gt=0)
    reserve_mb: float = Field(8.0, ge=0)


class DaemonConfig(_Section):
    """[daemon]: the service (hilctl/service/daemon.py)."""

    socket_path: str = "/run/hilctl/hilctl.sock"  # session requests; mode 0660
    socket_group: str = ""  # the operators' group of the socket (a name or gid; "": ours)
    out_dir: str = "/var/lib/hilctl/runs"  # where sessions submitted without --out go
    demodulator_retry_ms: float = Field(500.0, gt=0)  # reconnect period while it is away
    realtime_priority: int = Field(50, ge=0, le=99)  # SCHED_FIFO priority, 0: do not ask
    lock_memory: bool = True  # mlockall when permitted
    after_stop_ms: float = Field(200.0, ge=0)  # keep reading after a stop (the ramp is seen)
    reset_timeout_ms: float = Field(3000.0, gt=0)  # fresh needle track before each run


class LiveConfig(_Section):
    """[live]: the daemon's live view, a Foxglove WebSocket server (hilctl/recording). It is
    read-only (control stays on the UNIX socket) and binds a loopback address only."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = Field(8765, ge=0, le=65535)  # 0: any free port (the status says which)
    rate_hz: float = Field(50.0, gt=0, le=1000)  # per topic, decimated

    @field_validator("host")
    @classmethod
    def _loopback_only(cls, host: str) -> str:
        try:
            loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            raise ValueError(
                f"{host!r} is not a loopback address: the live view binds 127.0.0.1 or ::1 "
                "only (reach it from elsewhere through an SSH tunnel)"
            )
        return host


#: The sections of a scenario file that belong to the end effector's simulator: the truth
#: the controller does not know. hilctl carries them unread, to the simulator, which
#: validates them (``firmware_sim/config.py``); any other section hilctl does not know is an
#: error.
SIMULATOR_SECTIONS = ("plant", "scenario", "faults", "end_effector")


class HilctlConfig(_Section):
    """The whole file. Sections may be left out; each defaults to the nominal values."""

    needle: NeedleConfig = NeedleConfig()
    geometry: GeometryConfig = GeometryConfig()
    tissue: TissueConfig = TissueConfig()
    model: ModelConfig = ModelConfig()
    insertion: InsertionConfig = InsertionConfig()
    plan: PlanConfig = PlanConfig()
    force_profile: ForceProfileConfig = ForceProfileConfig()
    seeds: SeedsConfig = SeedsConfig()
    drive: DriveConfig = DriveConfig()
    controller: ControllerConfig = ControllerConfig()
    rl_apid: RlApidConfig = RlApidConfig()
    fbg: FbgConfig = FbgConfig()
    demodulator: DemodulatorConfig = DemodulatorConfig()
    can: CanConfig = CanConfig()
    loop: LoopConfig = LoopConfig()
    identify: IdentifyConfig = IdentifyConfig()
    drive_identification: DriveIdentificationConfig = DriveIdentificationConfig()
    live: LiveConfig = LiveConfig()
    output: OutputConfig = OutputConfig()
    daemon: DaemonConfig = DaemonConfig()
    # The simulator's sections (SIMULATOR_SECTIONS), as written: firmware_sim validates them.
    plant: dict[str, Any] = Field(default_factory=dict)
    scenario: dict[str, Any] = Field(default_factory=dict)
    faults: dict[str, Any] = Field(default_factory=dict)
    end_effector: dict[str, Any] = Field(default_factory=dict)

    def needle_params(self) -> NeedleParams:
        """The controller's model parameters (nominal tissue, not the plant's)."""
        return NeedleParams(
            flexural_rigidity_n_mm2=self.needle.flexural_rigidity_n_mm2,
            guide_to_tissue_mm=self.geometry.guide_to_tissue_mm,
            guide_to_force_mm=self.geometry.guide_to_force_mm,
            stiffness_n_per_mm2=self.tissue.stiffness_n_per_mm2,
            cutting_force_n=self.tissue.cutting_force_n,
            n_modes=self.model.n_modes,
        )

    def force_profile_value(self) -> ForceProfile:
        f = self.force_profile
        return ForceProfile(f.force_n, f.start_depth_mm, f.stop_depth_mm)
