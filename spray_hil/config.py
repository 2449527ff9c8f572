"""Configuration models: frozen pydantic v2 models loaded from YAML.

Every model forbids unknown keys, so a misspelt key is an error rather than a
silently ignored default. :func:`load_config` turns pydantic and YAML errors into
:class:`~spray_hil.errors.ConfigError` whose message names the file, the field
path and the reason. Parsing is pure: the caller reads the text (see
:func:`load_config_file` for the thin file-reading edge).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from spray_hil.errors import ConfigError

PositiveFloat = float


class Frozen(BaseModel):
    """Base for every config model: immutable, strict about keys, finite numbers."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


# --------------------------------------------------------------------- robot


class TankConfig(Frozen):
    """Pesticide tank: a draining liquid mass with two sloshing modes."""

    capacity_l: float = Field(20.0, gt=0, le=500)
    initial_l: float = Field(20.0, ge=0)
    liquid_density_kg_per_l: float = Field(1.0, gt=0, le=3)
    drain_l_per_min: float = Field(1.5, ge=0, description="spray flow while the robot sprays")
    slosh_mass_fraction: float = Field(0.3, ge=0, le=0.9, description="share of the liquid that sloshes")
    slosh_frequency_hz: float = Field(1.2, gt=0, le=20)
    slosh_damping_ratio: float = Field(0.08, ge=0, le=2)
    tank_offset_m: float = Field(-0.15, ge=-1, le=1, description="tank centre ahead (+) of the axle")

    @model_validator(mode="after")
    def _fits(self) -> "TankConfig":
        if self.initial_l > self.capacity_l:
            raise ValueError(f"initial_l={self.initial_l} exceeds capacity_l={self.capacity_l}")
        return self


class RobotConfig(Frozen):
    """Geometry and body of the differential-drive robot (paper §2, docs/design.md §2)."""

    name: str = Field("asr-01", pattern=r"^[A-Za-z0-9_\-]{1,64}$")
    wheel_radius_m: float = Field(0.05, gt=0, le=1)
    half_track_m: float = Field(0.2, gt=0, le=2, description="b: half of the axle length")
    body_mass_kg: float = Field(40.0, ge=0, le=1000, description="empty robot without liquid")
    body_yaw_inertia_kg_m2: float = Field(2.0, ge=0, le=1000)
    wheel_inertia_kg_m2: float = Field(2.0e-4, ge=0, le=10)
    rolling_resistance_coeff: float = Field(0.04, ge=0, le=1, description="soil rolling resistance")
    rolling_speed_smoothing_rad_s: float = Field(0.5, gt=0, description="wheel speed over which resistance builds up")
    gravity_m_s2: float = Field(9.81, gt=0)
    tank: TankConfig | None = TankConfig()


class MotorConfig(Frozen):
    """DC servo motor constants (paper §4; eq. 11)."""

    resistance_ohm: float = Field(0.628, gt=0, le=100)
    inductance_h: float = Field(0.1e-3, gt=0, le=1)
    torque_constant_n_m_per_a: float = Field(0.0255, gt=0, le=10)
    back_emf_v_s_per_rad: float = Field(0.067, gt=0, le=10)
    rotor_inertia_kg_m2: float = Field(0.062e-3, gt=0, le=1)
    viscous_damping_n_m_s_per_rad: float = Field(6.59e-6, ge=0, le=1)
    coulomb_friction_n_m: float = Field(0.0, ge=0, le=10)


class DriveConfig(Frozen):
    """Servo drive: gearbox, encoder, supply and current limit."""

    gear_ratio: float = Field(33.0, ge=1, le=1000, description="motor turns per wheel turn")
    gear_efficiency: float = Field(1.0, gt=0, le=1)
    encoder_counts_per_rev: int = Field(2048, ge=4, le=1 << 24, description="motor shaft, after quadrature")
    counter_bits: int = Field(32, ge=16, le=32)
    supply_voltage_v: float = Field(24.0, gt=0, le=600)
    current_limit_a: float = Field(5.5, gt=0, le=1000)
    command_resolution_v: float = Field(0.001, ge=0, le=1, description="voltage step the drive's command carries")


# ---------------------------------------------------------------- controller


class GuidanceConfig(Frozen):
    """Outer kinematic layer: pose error → wheel errors via the paper's inverse kinematics."""

    lookahead_m: float = Field(0.25, gt=0, le=10, description="line-of-sight distance for lateral error")
    max_navigation_angle_rad: float = Field(math.pi / 2, gt=0, le=math.pi)


class ObserverConfig(Frozen):
    """Per-wheel Kalman observer of angle, speed, acceleration and input disturbance."""

    disturbance_std_v_per_sqrt_s: float = Field(20.0, gt=0)
    acceleration_std_rad_s3_per_sqrt_s: float = Field(2.0e4, gt=0)
    extra_measurement_std_counts: float = Field(0.5, ge=0)


class SsmcConfig(Frozen):
    """Smooth sliding mode control (paper eqs. 13, 14, 19, 20) — sampled-data realization."""

    c1: float = Field(6.5, gt=0)
    c2: float = Field(25.0, gt=0)
    gamma: float = Field(0.95, gt=0, description="the paper's smooth reaching gain (continuous time)")
    reaching_rate_per_s: float = Field(60.0, gt=0, description="kappa: discrete reaching rate actually realized")
    compensate_disturbance: bool = True


class SmcConfig(Frozen):
    """Conventional sliding mode control with sgn(s) (paper eq. 12)."""

    c1: float = Field(6.5, gt=0)
    c2: float = Field(25.0, gt=0)
    beta_v: float = Field(1.0, gt=0, description="switching gain")
    compensate_disturbance: bool = True


class FuzzyConfig(Frozen):
    """Fuzzy PD(+I) controller: normalising gains of e, de and the output voltage."""

    error_scale_rad: float = Field(2.0, gt=0)
    rate_scale_rad_s: float = Field(20.0, gt=0)
    output_scale_v: float = Field(12.0, gt=0)
    integral_gain_v_per_rad_s: float = Field(0.0, ge=0)
    feedforward: bool = Field(False, description="model feed-forward; off: the cited fuzzy controllers have no model")


class PidConfig(Frozen):
    """Parallel PID on the motor angle error with a filtered derivative."""

    kp_v_per_rad: float = Field(0.3, ge=0)
    ki_v_per_rad_s: float = Field(0.3, ge=0)
    kd_v_s_per_rad: float = Field(0.02, ge=0)
    derivative_filter_hz: float = Field(100.0, gt=0)
    feedforward: bool = Field(False, description="model feed-forward; off: the baseline is plain PID")


ControllerKind = Literal["ssmc", "smc", "fuzzy", "pid", "ssmc-literal"]


class ControllerConfig(Frozen):
    kind: ControllerKind = "ssmc"
    rate_hz: float = Field(1000.0, ge=10, le=20000)
    guidance: GuidanceConfig = GuidanceConfig()
    observer: ObserverConfig = ObserverConfig()
    ssmc: SsmcConfig = SsmcConfig()
    smc: SmcConfig = SmcConfig()
    fuzzy: FuzzyConfig = FuzzyConfig()
    pid: PidConfig = PidConfig()
    voltage_margin: float = Field(0.95, gt=0, le=1, description="share of the supply the controller may command")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


# -------------------------------------------------------------- disturbances


class DisturbanceConfig(Frozen):
    """Greenhouse disturbances (docs/design.md §3.7), seeded and reproducible.

    The paper's unit-less amplitudes ("dt = 100·randn", "dt = 1000·sin(2πt)") are
    read as wheel-axle load torques: ``paper_unit_n_m`` N·m at the wheel per paper unit.
    """

    paper_unit_n_m: float = Field(0.001, ge=0, description="N·m at the wheel per unit of the paper's dt")
    white_noise_paper_units: float = Field(0.0, ge=0, description="std of the paper's randn term")
    white_noise_period_s: float = Field(0.01, gt=0, description="zero-order hold of the white noise")
    sine_paper_units: float = Field(0.0, ge=0)
    sine_frequency_hz: float = Field(1.0, ge=0)
    constant_load_n_m: float = Field(0.0, ge=-100, le=100, description="steady load at each wheel (a slope, a hose)")
    rough_soil_std_n_m: float = Field(0.0, ge=0, description="coloured terrain torque at the wheel")
    rough_soil_correlation_m: float = Field(0.05, gt=0, description="correlation length of the soil")
    motor_mismatch: float = Field(0.0, ge=-0.5, le=0.5, description="right motor constants scaled by 1+x, left by 1-x")
    slosh: bool = True
    drain: bool = True


# ----------------------------------------------------------------- scenarios

ScenarioName = Literal["straight", "circle", "curve", "rows"]


class ScenarioConfig(Frozen):
    """Reference trajectories and initial poses (docs/design.md §4)."""

    duration_s: float = Field(10.0, gt=0, le=3600)
    straight_speed_m_s: float = Field(0.3, gt=0, le=10)
    circle_radius_m: float = Field(1.0, gt=0, le=100)
    circle_speed_m_s: float = Field(0.3, gt=0, le=10)
    curve_time_scale: float = Field(0.06, gt=0, le=10, description="dimensionless x advance per second")
    rows_count: int = Field(3, ge=1, le=100)
    rows_length_m: float = Field(4.0, gt=0, le=500)
    rows_spacing_m: float = Field(0.8, gt=0, le=20)
    rows_speed_m_s: float = Field(0.3, gt=0, le=10)
    settle_tolerance_m: float = Field(0.03, gt=0, description="position error that counts as settled")
    disturbance: dict[ScenarioName, DisturbanceConfig] = Field(default_factory=dict)


class PhysicsConfig(Frozen):
    substeps: int = Field(4, ge=1, le=1000, description="physics steps per control period")


class Config(Frozen):
    """The whole run configuration."""

    robot: RobotConfig = RobotConfig()
    motor: MotorConfig = MotorConfig()
    drive: DriveConfig = DriveConfig()
    controller: ControllerConfig = ControllerConfig()
    scenario: ScenarioConfig = ScenarioConfig()
    physics: PhysicsConfig = PhysicsConfig()
    seed: int = Field(1, ge=0, le=2**32 - 1)
    hil: dict[str, Any] = Field(
        default_factory=dict,
        description="bus, drive, loop, telemetry and recording sections; validated by spray_hil.runtime.hil_config",
    )

    def disturbance_for(self, scenario: ScenarioName) -> DisturbanceConfig:
        return self.scenario.disturbance.get(scenario, DisturbanceConfig())

    def with_controller(self, kind: ControllerKind) -> "Config":
        return self.model_copy(update={"controller": self.controller.model_copy(update={"kind": kind})})


def _format_validation_error(source: str, err: ValidationError) -> str:
    lines = [f"{source}: invalid configuration"]
    for e in err.errors():
        where = ".".join(str(p) for p in e["loc"]) or "<root>"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key (misspelt?)"
        lines.append(f"  {where}: {msg} (got {e.get('input')!r})" if e["type"] != "extra_forbidden" else f"  {where}: {msg}")
    return "\n".join(lines)


def parse_config(text: str, source: str = "<string>", model: type[BaseModel] = Config) -> Any:
    """Parse YAML text into ``model``; every failure is a ConfigError naming ``source``."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1} column {mark.column + 1}" if mark is not None else ""
        reason = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{source}:{where}: not valid YAML: {reason}") from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: top level must be a mapping of sections, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(source, exc)) from exc
    except (TypeError, ValueError, RecursionError) as exc:  # pathological inputs pydantic does not wrap
        raise ConfigError(f"{source}: invalid configuration: {exc}") from exc


def load_config_file(path: str | Path, model: type[BaseModel] = Config) -> Any:
    """Read and parse a YAML config file (the I/O edge of this module)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise ConfigError(f"{p}: config file not found") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read config file: {exc}") from exc
    return parse_config(text, str(p), model)


def load_builtin_config(name: str) -> Config:
    """A shipped config by name (``asr``, ``paper``), read as package data."""
    from spray_hil.resources import builtin_config

    entry = builtin_config(name)
    cfg: Config = parse_config(entry.read_text(encoding="utf-8"), f"{name} (built-in config)")
    return cfg


def resolve_config(arg: str | None) -> Config:
    """A CLI ``--config`` value: a path, a built-in name (``asr``/``paper``), or None → asr."""
    if arg is None:
        return load_builtin_config("asr")
    p = Path(arg)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return load_config_file(p)
    return load_builtin_config(arg)


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def with_overrides(cfg: Config, overrides: dict[str, Any], source: str = "<overrides>") -> Config:
    """A copy of ``cfg`` with nested ``overrides`` merged in and validated again."""
    try:
        return Config.model_validate(_merge(cfg.model_dump(), overrides))
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(source, exc)) from exc
