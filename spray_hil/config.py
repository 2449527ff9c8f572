"""Configuration models: frozen pydantic v2 models loaded from YAML.

Every model forbids unknown keys, so a misspelt key is an error rather than a
silently ignored default. :func:`parse_config` turns pydantic and YAML errors into
:class:`~spray_hil.errors.ConfigError` whose message names the file, the field
path and the reason, one line per wrong field (:mod:`spray_hil.config_base`).
Parsing is pure: the caller reads the text (see :func:`load_config_file` for the
thin file-reading edge). The ``hil:`` section is typed (:mod:`spray_hil.hil_config`)
and validated with the rest, by every command.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from annotated_types import Le
from pydantic import BaseModel, Field, ValidationError, model_validator

from spray_hil.config_base import Frozen, format_validation_error
from spray_hil.errors import ConfigError
from spray_hil.hil_config import HilConfig
from spray_hil.protocol import ProtocolConfig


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

    @property
    def no_load_speed_rad_s_per_v(self) -> float:
        """C/A3 of eq. 17 (Kt / (Ra·B + Kt·Ke)), as :class:`spray_hil.motor.MotorCoefficients`
        computes it; here so that the config's own checks need nothing but the config."""
        kt = self.torque_constant_n_m_per_a
        return kt / (self.resistance_ohm * self.viscous_damping_n_m_s_per_rad + kt * self.back_emf_v_s_per_rad)


class DriveConfig(Frozen):
    """Servo drive: gearbox, encoder, supply and current limit."""

    gear_ratio: float = Field(33.0, ge=1, le=1000, description="motor turns per wheel turn")
    gear_efficiency: float = Field(1.0, gt=0, le=1)
    encoder_counts_per_rev: int = Field(2048, ge=4, le=1 << 24, description="motor shaft, after quadrature")
    counter_bits: int = Field(32, ge=16, le=32)
    supply_voltage_v: float = Field(24.0, gt=0, le=600)
    current_limit_a: float = Field(5.5, gt=0, le=1000)
    command_resolution_v: float = Field(0.001, ge=0, le=1, description="voltage step the drive's command carries")
    command: Literal["voltage", "current"] = Field(
        "voltage", description="what the drive is commanded in: terminal voltage (our protocol) or current target "
        "(a CiA 402 drive in CST closing its own current loop); picks the controller's plant model, its limit and "
        "units, and the offline simulator's drive front-end (docs/cia402.md)")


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

# The laws the comparison reports (docs/results.md). ``ssmc-paper`` is not a controller kind but a
# config variant: the same ``ssmc`` law (same code, same compiled kernel, same HIL path) with
# ``controller.ssmc_paper`` as its parameters, so the tuned and the paper's surface run side by side.
LawName = Literal["ssmc", "ssmc-paper", "smc", "fuzzy", "pid"]
COMPARED_LAWS: tuple[LawName, ...] = ("ssmc", "ssmc-paper", "smc", "fuzzy", "pid")


class ControllerConfig(Frozen):
    kind: ControllerKind = "ssmc"
    rate_hz: float = Field(1000.0, ge=10, le=20000)
    guidance: GuidanceConfig = GuidanceConfig()
    observer: ObserverConfig = ObserverConfig()
    ssmc: SsmcConfig = SsmcConfig()
    ssmc_paper: SsmcConfig = Field(
        SsmcConfig(), description="the paper's surface (c1 = 6.5, c2 = 25) for the ssmc-paper variant of the comparison"
    )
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


def _wire_limit() -> float:
    for bound in ProtocolConfig.model_fields["voltage_limit_v"].metadata:
        if isinstance(bound, Le):
            return float(bound.le)  # type: ignore[arg-type]
    raise AssertionError("ProtocolConfig.voltage_limit_v has no upper bound")


# the largest |voltage| a command frame carries: the drives' clamp never exceeds it
_WIRE_VOLTAGE_MAX_V = _wire_limit()

_M = TypeVar("_M", bound=BaseModel)


def _derived(model: _M, **values: Any) -> _M:
    """``model`` with derived ``values``, still counted as unset: a later re-validation
    (:func:`with_overrides`) derives them again instead of freezing them as given."""
    return type(model).model_construct(_fields_set=set(model.model_fields_set), **{**dict(model), **values})


class Config(Frozen):
    """The whole run configuration."""

    robot: RobotConfig = RobotConfig()
    motor: MotorConfig = MotorConfig()
    drive: DriveConfig = DriveConfig()
    controller: ControllerConfig = ControllerConfig()
    scenario: ScenarioConfig = ScenarioConfig()
    physics: PhysicsConfig = PhysicsConfig()
    seed: int = Field(1, ge=0, le=2**32 - 1)
    hil: HilConfig = HilConfig()

    @model_validator(mode="after")
    def _derive_hil(self) -> "Config":
        """The drives' supply and counter width follow from the rest of the config."""
        supply = min(self.drive.supply_voltage_v, _WIRE_VOLTAGE_MAX_V)
        protocol, logic = self.hil.protocol, self.hil.drive_logic
        if "supply_voltage_v" in logic.model_fields_set and logic.supply_voltage_v != supply:
            raise ValueError(
                f"hil.drive_logic.supply_voltage_v={logic.supply_voltage_v} differs from the drives' supply "
                f"{supply} V: set drive.supply_voltage_v instead"
            )
        if "voltage_limit_v" not in protocol.model_fields_set:
            protocol = _derived(protocol, voltage_limit_v=supply)
        if protocol.voltage_limit_v < self.controller.voltage_margin * self.drive.supply_voltage_v:
            raise ValueError(
                f"hil.protocol.voltage_limit_v={protocol.voltage_limit_v} is below what the controller may "
                f"command ({self.controller.voltage_margin} × {self.drive.supply_voltage_v} V)"
            )
        # the controller unwraps the counter from one SYNC to the next: a period's travel at
        # top speed must stay well inside half the counter's range
        top_rad_s = self.drive.supply_voltage_v * self.motor.no_load_speed_rad_s_per_v
        per_period = top_rad_s * self.drive.encoder_counts_per_rev / (2 * math.pi) * self.controller.period_ns * 1e-9
        if 2 * per_period >= 2 ** (protocol.counts_width_bits - 1):
            raise ValueError(
                f"hil.protocol.counts_width_bits={protocol.counts_width_bits} is too narrow: at top speed the "
                f"encoder moves {per_period:.0f} counts per control period, which needs at least "
                f"{int(2 * per_period).bit_length() + 1} bits to unwrap"
            )
        driver = self.hil.loop.driver
        if driver == "cia402" and self.drive.command != "current":
            raise ValueError("hil.loop.driver: cia402 commands the drives' current (CST): set drive.command: current")
        if self.drive.command == "current" and driver != "cia402":
            raise ValueError(f"drive.command: current needs a drive family that closes the current loop "
                             f"(hil.loop.driver: cia402), not {driver!r}")
        hil = _derived(self.hil, protocol=protocol, drive_logic=_derived(logic, supply_voltage_v=supply))
        # pydantic refuses a replacement instance from a top-level validator; this one is still
        # being built (nothing else holds it), so setting the field in place keeps it immutable to callers
        object.__setattr__(self, "hil", hil)
        return self

    def disturbance_for(self, scenario: ScenarioName) -> DisturbanceConfig:
        return self.scenario.disturbance.get(scenario, DisturbanceConfig())

    def with_controller(self, kind: ControllerKind) -> "Config":
        return self.model_copy(update={"controller": self.controller.model_copy(update={"kind": kind})})

    def with_law(self, name: LawName | ControllerKind) -> "Config":
        """The config that runs one law of the comparison: a controller kind, or ``ssmc-paper``
        (kind ``ssmc`` with ``controller.ssmc_paper`` as its parameters)."""
        if name == "ssmc-paper":
            c = self.controller
            return self.model_copy(update={"controller": c.model_copy(update={"kind": "ssmc", "ssmc": c.ssmc_paper})})
        return self.with_controller(name)


def parse_config(text: str, source: str = "<string>", model: type[BaseModel] = Config) -> Any:
    """Parse YAML text into ``model``; every failure is a ConfigError naming ``source``.

    A document with nothing in it (empty, only comments, ``null`` or ``{}``) is refused: a file
    someone named on purpose and left empty would otherwise run on defaults nobody chose.
    """
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1} column {mark.column + 1}" if mark is not None else ""
        reason = " ".join(str(getattr(exc, "problem", None) or exc).split())
        raise ConfigError(f"{source}:{where}: not valid YAML: {reason}") from exc
    if data is None or data == {}:
        raise ConfigError(f"{source}: {_empty_hint(model)}")
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: top level must be a mapping of sections, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from exc
    except (TypeError, ValueError, RecursionError) as exc:  # pathological inputs pydantic does not wrap
        raise ConfigError(f"{source}: invalid configuration: {' '.join(str(exc).split())}") from exc


def _empty_hint(model: type[BaseModel]) -> str:
    if model is Config:
        from spray_hil.resources import builtin_config_names

        return f"empty config file — name a built-in ({', '.join(builtin_config_names())}) or give a full config"
    return "empty file — give at least one setting, or do not name the file"


def config_from_dict(data: Any, source: str) -> Config:
    """A config from an already parsed mapping (e.g. the one a flight record carries)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a configuration must be a mapping of sections, got {type(data).__name__}")
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from exc


def load_config_file(path: str | Path, model: type[BaseModel] = Config) -> Any:
    """Read and parse a YAML config file (the I/O edge of this module)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise ConfigError(f"{p}: config file not found") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read config file: {' '.join(str(exc).split())}") from exc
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


def with_overrides(cfg: Config, overrides: dict[str, Any], source: str = "<overrides>",
                   labels: dict[str, str] | None = None) -> Config:
    """A copy of ``cfg`` with nested ``overrides`` merged in and validated again, through the
    same path as a file. ``labels`` names the fields as the user gave them (e.g.
    ``{"hil.transport.port": "--port"}``), so an error says ``--port``, not the field path.

    Only what was given is carried over (``exclude_unset``): derived values (the ``hil:``
    voltage limits) are derived again from the overridden config.
    """
    try:
        return Config.model_validate(_merge(cfg.model_dump(exclude_unset=True), overrides))
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc, labels=labels)) from exc
