"""Configuration: TOML files validated by pydantic (spec §7, style.md §7).

Every section is a model with ``extra="forbid"`` so that a typo is an error, units are in the
key names, and every key has the documented nominal default of spec §2 (an empty file is the
nominal scenario). :func:`load_config` is the one place that reads TOML; it turns every
problem into a :class:`~hilctl.errors.ConfigError` whose message is one line,
``FILE: section.key: what is wrong``.
"""

from __future__ import annotations

import difflib
import itertools
import json
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from hilctl.core.fbg import FbgLayout
from hilctl.core.identify import IdentifySettings
from hilctl.core.needle import ForceProfile, NeedleParams, flexural_rigidity_n_mm2
from hilctl.errors import ConfigError
from hilctl.io.can_protocol import signal_limits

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
    gamma: float = Field(0.90, ge=0, le=1)
    jacobian_sign: Literal[-1, 1] = 1
    sigma_min: float = Field(0.2, gt=0)
    sigma_max: float = Field(5.0, gt=0)
    sigma_init: float = Field(1.0, gt=0)
    error_scale_n: float = Field(1.0, gt=0)
    rate_scale_n: float = Field(0.05, gt=0)
    accel_scale_n: float = Field(0.05, gt=0)
    gain_max_factor: float = Field(2.0, ge=1)
    gain_min_factor: float = Field(0.25, ge=0, le=1)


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
    replan_force_fraction: float = Field(0.95, gt=0, le=1)
    replan_regularization_mm2_per_n2: float = Field(1e-3, ge=0)
    replan_segment_mm: float = Field(5.0, gt=0)
    replan_smoothing_mm2_per_n2: float = Field(3e-3, ge=0)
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


class DaemonConfig(_Section):
    """[daemon]: the service (hilctl/service/daemon.py)."""

    socket_path: str = "/run/hilctl/hilctl.sock"  # session requests; mode 0660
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
        import ipaddress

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
    live: LiveConfig = LiveConfig()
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


def _cross_checks(cfg: HilctlConfig) -> list[tuple[str, str]]:
    """Rules that span keys; each problem names the key a user should change."""
    out: list[tuple[str, str]] = []
    n, g, ins = cfg.needle, cfg.geometry, cfg.insertion
    if n.inner_diameter_mm >= n.outer_diameter_mm:
        out.append(
            (
                "needle.inner_diameter_mm",
                f"{n.inner_diameter_mm} must be below outer_diameter_mm ({n.outer_diameter_mm})",
            )
        )
    if g.guide_to_force_mm >= g.guide_to_tissue_mm:
        out.append(
            (
                "geometry.guide_to_force_mm",
                f"{g.guide_to_force_mm} mm must be below guide_to_tissue_mm "
                f"({g.guide_to_tissue_mm} mm): the force acts between guide and tissue",
            )
        )
    if g.guide_to_tissue_mm + ins.depth_mm > n.length_mm:
        out.append(
            (
                "insertion.depth_mm",
                f"{ins.depth_mm} mm is beyond the needle: guide_to_tissue_mm + depth_mm = "
                f"{g.guide_to_tissue_mm + ins.depth_mm} mm > needle.length_mm = "
                f"{n.length_mm} mm",
            )
        )
    if cfg.model.step_mm > ins.depth_mm:
        out.append(("model.step_mm", f"{cfg.model.step_mm} mm is larger than insertion.depth_mm"))
    if cfg.plan.force_stop_depth_mm > ins.depth_mm:
        out.append(
            (
                "plan.force_stop_depth_mm",
                f"{cfg.plan.force_stop_depth_mm} mm is beyond insertion.depth_mm "
                f"({ins.depth_mm} mm)",
            )
        )
    fp = cfg.force_profile
    if fp.start_depth_mm > fp.stop_depth_mm:
        out.append(
            (
                "force_profile.start_depth_mm",
                f"{fp.start_depth_mm} mm is after stop_depth_mm ({fp.stop_depth_mm} mm)",
            )
        )
    for i, d in enumerate(cfg.seeds.depths_mm):
        if not 0.0 < d <= ins.depth_mm:
            out.append(
                (f"seeds.depths_mm[{i}]", f"{d} mm is outside the insertion (0, {ins.depth_mm}] mm")
            )
    f = cfg.fbg
    n_fib, n_gr = len(f.fibre_angles_deg), len(f.grating_positions_from_tip_mm)
    if n_fib < 3:
        msg = f"{n_fib} fibres: at least 3 are needed to separate bending from the common mode"
        out.append(("fbg.fibre_angles_deg", msg))
    if len(f.center_wavelengths_nm) != n_fib or any(
        len(row) != n_gr for row in f.center_wavelengths_nm
    ):
        msg = f"needs {n_fib} lists (one per fibre) of {n_gr} values (one per grating)"
        out.append(("fbg.center_wavelengths_nm", msg))
    elif f.calibration_per_mm is not None and np.asarray(f.calibration_per_mm).shape != (
        n_gr,
        2,
        n_fib,
    ):
        out.append(("fbg.calibration_per_mm", f"needs shape {n_gr} × 2 × {n_fib}"))
    if cfg.demodulator.kind == "replay" and not cfg.demodulator.replay_path:
        out.append(("demodulator.replay_path", 'is needed when kind = "replay"'))
    if cfg.rl_apid.sigma_min > cfg.rl_apid.sigma_max:
        out.append(("rl_apid.sigma_min", "must not exceed sigma_max"))
    if any(b <= a for a, b in zip(cfg.seeds.depths_mm, cfg.seeds.depths_mm[1:], strict=False)):
        out.append(("seeds.depths_mm", "depths must increase"))
    out += _dbc_checks(cfg)
    return out


def _dbc_checks(cfg: HilctlConfig) -> list[tuple[str, str]]:
    """Every value that ends up in a CAN signal, against that signal's range in the DBC
    (read from the DBC, so that the two cannot drift apart). Out of range, the encoder
    would refuse the frame mid-run, or the end effector could not report the value that a
    safety stop watches for. A limit on a sum (the depth and force stops) names the key
    that alone is out of range, else the margin."""
    ins, loop, plan = cfg.insertion, cfg.loop, cfg.plan
    checks: tuple[tuple[tuple[tuple[str, float], ...], str, str, str], ...] = (
        # ((key, value), ...) summed; message; signal; what the signal carries
        ((("insertion.speed_mm_s", ins.speed_mm_s),), "StageCommand", "SpeedMmS", "stage speed"),
        ((("insertion.depth_mm", ins.depth_mm),), "StageCommand", "TargetDepthMm", "target depth"),
        (
            (("insertion.depth_mm", ins.depth_mm), ("loop.depth_margin_mm", loop.depth_margin_mm)),
            "StageStatus",
            "DepthMm",
            "reported depth; insertion.depth_mm + loop.depth_margin_mm is the depth stop",
        ),
        (
            (("controller.command_limit_mm", cfg.controller.command_limit_mm),),
            "DriveCommand",
            "SetpointMm",
            "pusher setpoint",
        ),
        (
            (("plan.max_force_n", plan.max_force_n), ("loop.force_margin_n", loop.force_margin_n)),
            "DriveStatus",
            "ForceN",
            "reported force; plan.max_force_n + loop.force_margin_n is the force stop",
        ),
    )
    out = []
    for terms, message, signal, what in checks:
        lo, hi = signal_limits(message, signal)
        value = sum(v for _, v in terms)
        if lo <= value <= hi:
            continue
        key = next((k for k, v in terms if not lo <= v <= hi), terms[-1][0])
        text = f"{value:g} is outside the DBC's {message}.{signal} range [{lo:g}, {hi:g}]"
        out.append((key, f"{text} ({what})"))
    return out


def first_error(errors: list[Any]) -> Any:
    """The error to report: an unknown key first (a typo also makes the intended key
    "missing", and the unknown key with its suggestion is what the user needs to see)."""
    return next((e for e in errors if e.get("type") == "extra_forbidden"), errors[0])


def describe_error(err: Mapping[str, Any], model: type[BaseModel]) -> tuple[str, str]:
    loc = err.get("loc", ())
    path = ""
    for part in loc:
        path += f"[{part}]" if isinstance(part, int) else (f".{part}" if path else str(part))
    msg = str(err.get("msg", "invalid"))
    if err.get("type") == "extra_forbidden":
        known = _known_keys(model, [p for p in loc[:-1] if isinstance(p, str)])
        close = difflib.get_close_matches(str(loc[-1]), known, n=1)
        msg = "unknown key" + (f" (did you mean '{close[0]}'?)" if close else "")
        if known:
            msg += f"; known here: {', '.join(sorted(known))}"
    elif "input" in err and err.get("type") not in ("missing",):
        msg += f" (got {err['input']!r})"
    return path or "(top level)", msg


def _known_keys(model: type[BaseModel], path: list[str]) -> list[str]:
    current: Any = model
    for name in path:
        field = current.model_fields.get(name) if hasattr(current, "model_fields") else None
        if field is None:
            return []
        ann = field.annotation
        args = getattr(ann, "__args__", ())
        current = next((a for a in (ann, *args) if hasattr(a, "model_fields")), None)
        if current is None:
            return []
    return list(current.model_fields) if hasattr(current, "model_fields") else []


_M = TypeVar("_M", bound=BaseModel)


def validated(model: type[_M], data: Any, source: str) -> _M:
    """``data`` as ``model``, or :class:`ConfigError` with one line,
    ``SOURCE: section.key: what is wrong (and N more problems)``."""
    try:
        return model.model_validate(data)
    except ValidationError as err:
        path, msg = describe_error(first_error(err.errors()), model)
        more = len(err.errors()) - 1
        extra = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
        raise ConfigError(f"{source}: {path}: {msg}{extra}") from None


def read_text(path: Path) -> str:
    """A config, session or study file's text; ConfigError (one line) if it cannot be read."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: cannot read: {err}") from None


def read_toml(path: Path) -> dict[str, Any]:
    """A TOML file, decoded; ConfigError (one line) on a read or syntax error."""
    try:
        return tomllib.loads(read_text(path))
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: TOML syntax: {err}") from None


def parse_config(data: dict[str, Any], source: str = "<config>") -> HilctlConfig:
    """Validate a decoded TOML document; raises :class:`ConfigError` (one line)."""
    cfg = validated(HilctlConfig, data, source)
    problems = _cross_checks(cfg)
    if problems:
        path, msg = problems[0]
        raise ConfigError(f"{source}: {path}: {msg}")
    return cfg


#: Keys that name a file or directory: relative to the config file that names them.
PATH_KEYS = (("demodulator", "replay_path"), ("daemon", "socket_path"), ("daemon", "out_dir"))


def _resolve_paths(data: dict[str, Any], base: Path) -> dict[str, Any]:
    """A relative path in ``data`` made absolute against ``base`` (the file's directory), so
    that a config means the same from any working directory."""
    out = dict(data)
    for section, key in PATH_KEYS:
        sec = out.get(section)
        value = sec.get(key) if isinstance(sec, dict) else None
        if isinstance(value, str) and value and not Path(value).is_absolute():
            out[section] = {**sec, key: str((base / value).resolve())}  # type: ignore[dict-item]
    return out


def load_config(path: str | Path) -> HilctlConfig:
    """Read and validate a TOML config file; raises :class:`ConfigError` (one line)."""
    p = Path(path)
    if p.suffix == ".json":  # what hilctl hands a process it starts (the resolved config)
        try:
            data = json.loads(read_text(p))
        except json.JSONDecodeError as err:
            raise ConfigError(f"{p}: JSON syntax: {err}") from None
        return parse_config(data, str(p))
    return parse_config(_resolve_paths(read_toml(p), p.resolve().parent), str(p))
