"""The ``hil:`` section of a config file: bus, drives, loop, telemetry and recording.

The core :class:`~spray_hil.config.Config` keeps that section opaque (the core
must not depend on python-can or Zenoh); every CLI command validates it here,
so a misspelt key under ``hil:`` is refused by ``sim`` as well as by ``run``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError

from spray_hil.drivers.transport import TransportConfig
from spray_hil.config import Config, Frozen, _format_validation_error, resolve_config
from spray_hil.drive_logic import DriveLogicConfig
from spray_hil.errors import ConfigError
from spray_hil.protocol import ProtocolConfig
from spray_hil.runtime.telemetry import TelemetryConfig


class LoopConfig(Frozen):
    """The real-time controller loop."""

    time_mode: Literal["realtime", "lockstep"] = "realtime"
    driver: str = Field("can", description="drive family, from the spray_hil.drivers registry")
    feedback_timeout_fraction: float = Field(0.8, gt=0, le=10, description="wait for feedback this share of a period")
    lockstep_feedback_timeout_s: float = Field(2.0, gt=0, le=60, description="lockstep: how long a SYNC may take")
    max_missed_feedback: int = Field(10, ge=1, le=1000, description="consecutive missing feedbacks → safe stop")
    max_stall_s: float = Field(0.025, gt=0, le=10, description="a loop stalled longer → safe stop (drive watchdog: 50 ms)")
    startup_timeout_s: float = Field(5.0, gt=0, le=120)
    spin_us: int = Field(300, ge=0, le=5000, description="busy-wait this long before each deadline")


class RecorderSection(Frozen):
    enabled: bool = True
    path: str | None = Field(None, description="MCAP file; default out/<command>/<robot>-<time>.mcap")
    queue_size: int = Field(65536, ge=16)


class HilConfig(Frozen):
    transport: TransportConfig = TransportConfig(interface="socketcand", channel="can0", port=29536)
    protocol: ProtocolConfig = ProtocolConfig()
    drive_logic: DriveLogicConfig = DriveLogicConfig()
    loop: LoopConfig = LoopConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    recorder: RecorderSection = RecorderSection()


def hil_config(cfg: Config, source: str = "config") -> HilConfig:
    try:
        hil = HilConfig.model_validate(cfg.hil)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(f"{source} (hil section)", exc).replace("\n  ", "\n  hil.")) from exc
    # the drives' supply is the robot's; the wire format carries at most ±32.767 V
    supply = min(cfg.drive.supply_voltage_v, 32.767)
    protocol = hil.protocol
    if "voltage_limit_v" not in cfg.hil.get("protocol", {}):
        protocol = protocol.model_copy(update={"voltage_limit_v": supply})
    if protocol.voltage_limit_v < cfg.controller.voltage_margin * cfg.drive.supply_voltage_v:
        raise ConfigError(
            f"{source}: hil.protocol.voltage_limit_v={protocol.voltage_limit_v} is below what the controller may "
            f"command ({cfg.controller.voltage_margin} × {cfg.drive.supply_voltage_v} V)"
        )
    # the controller unwraps the counter from one SYNC to the next: a period's travel at
    # top speed must stay well inside half the counter's range
    from spray_hil.motor import coefficients

    top_rad_s = cfg.drive.supply_voltage_v * coefficients(cfg.motor).no_load_speed_per_volt
    per_period = top_rad_s * cfg.drive.encoder_counts_per_rev / (2 * 3.141592653589793) * cfg.controller.period_ns * 1e-9
    if 2 * per_period >= 2 ** (protocol.counts_width_bits - 1):
        raise ConfigError(
            f"{source}: hil.protocol.counts_width_bits={protocol.counts_width_bits} is too narrow: at top speed the "
            f"encoder moves {per_period:.0f} counts per control period, which needs at least "
            f"{int(2 * per_period).bit_length() + 1} bits to unwrap"
        )
    logic = hil.drive_logic.model_copy(update={"supply_voltage_v": supply})
    return hil.model_copy(update={"protocol": protocol, "drive_logic": logic})


def load_run_config(arg: str | None) -> tuple[Config, HilConfig]:
    """A CLI ``--config`` value → the validated core config and its HIL section."""
    cfg = resolve_config(arg)
    return cfg, hil_config(cfg, str(arg or "asr"))


def default_log_path(command: str, robot: str, stamp: str) -> Path:
    return Path("out") / command / f"{robot}-{stamp}.mcap"
