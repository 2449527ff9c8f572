"""The ``hil:`` section of a run configuration: bus, drives, loop, telemetry and recording.

Pure models (pydantic only): the CLI, ``spray-hil sim`` and the run-time services all
validate the same :class:`HilConfig` as part of :class:`spray_hil.config.Config`, so a
misspelt key under ``hil:`` is refused by every command alike, without importing
python-can, Zenoh or MCAP. The values that follow from the rest of the config (the drives'
supply, the encoder counter width) are derived and checked in ``Config`` itself.
The drive protocol's and the drive firmware's models live with their logic
(:class:`spray_hil.protocol.ProtocolConfig`, :class:`spray_hil.drive_logic.DriveLogicConfig`).
"""

from __future__ import annotations

import ipaddress
import json
import re
from pathlib import Path
from typing import Any, Final, Literal, get_args

from pydantic import Field, field_validator, model_validator

from spray_hil.cia402 import Cia402Config
from spray_hil.config_base import Frozen
from spray_hil.drive_logic import DriveLogicConfig
from spray_hil.protocol import ProtocolConfig

# ------------------------------------------------------------------ transport

# sprayhub: the project's hub over its binary link (spray_hil.virtual_bus.fastlink_bus)
Interface = Literal["socketcan", "socketcand", "sprayhub", "virtual"]
# UDP multicast is deliberately not among them: it would send traffic off the machine
ALLOWED_INTERFACES: Final[tuple[str, ...]] = get_args(Interface)
SOCKETCAND_DEFAULT_PORT: Final = 29536  # the project's hub and `spray-hil bus` listen here by default


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class TransportConfig(Frozen):
    """Where the CAN bus is. ``bitrate_bps`` documents the physical bus (used for the
    bus-load budget); SocketCAN takes its bitrate from ``ip link``, not from here."""

    # the project's hub over its binary link; `socketcand` for a socketcand daemon in front of a
    # robot's can0 (or any stock client), `socketcan` for can0/vcan0 on the machine itself
    interface: Interface = "sprayhub"
    channel: str = Field("can0", min_length=1)
    host: str = "127.0.0.1"
    port: int = Field(SOCKETCAND_DEFAULT_PORT, ge=1, le=65535)
    bitrate_bps: int = Field(1_000_000, gt=0)
    receive_own_messages: bool = False
    tcp_tune: bool = Field(True, description="socketcand: TCP_NODELAY / QUICKACK for low latency")
    connect_timeout_ns: int = Field(10_000_000_000, gt=0, description="socketcand: wait this long for the server")
    allow_remote: bool = Field(False, description="socketcand: permit a non-loopback host")

    @model_validator(mode="after")
    def _loopback_unless_allowed(self) -> TransportConfig:
        if self.interface in ("socketcand", "sprayhub") and not self.allow_remote and not is_loopback(self.host):
            raise ValueError(
                f"{self.interface} host {self.host!r} is not a loopback address; set allow_remote: true to reach another machine"
            )
        return self


# ----------------------------------------------------------------------- loop


class LoopConfig(Frozen):
    """The real-time controller loop."""

    time_mode: Literal["realtime", "lockstep"] = "realtime"
    driver: str = Field("can", description="drive family, from the spray_hil.drivers registry")
    feedback_timeout_fraction: float = Field(0.8, gt=0, le=10, description=(
        "feedback is due this share of a period after its SYNC's deadline (real time: the loop collects it a "
        "period later, and waits past then only for a share above 1)"))
    # well below the virtual drives' stretched lockstep watchdog (2 s): a frame lost on the bus
    # (a fault script's drop) costs one coasted cycle, not a watchdog trip
    lockstep_feedback_timeout_s: float = Field(0.5, gt=0, le=60, description="lockstep: how long a SYNC may take")
    max_missed_feedback: int = Field(10, ge=1, le=1000, description="consecutive missing feedbacks → safe stop")
    max_stall_s: float = Field(0.025, gt=0, le=10, description="a loop stalled longer → safe stop (drive watchdog: 50 ms)")
    # the observer's estimate is the controller's only picture of the wheels: one beyond any speed
    # the motor can reach has diverged (a loop starved of its periods can do that: it then steers
    # the robot full-scale both ways) and must stop the run, not steer it
    max_speed_estimate_ratio: float = Field(
        5.0, gt=1, le=100,
        description="an estimated motor speed beyond this × its no-load speed at the drive's supply ...")
    max_speed_estimate_cycles: int = Field(5, ge=1, le=1000, description="... for this many cycles in a row → safe stop")
    startup_timeout_s: float = Field(5.0, gt=0, le=120)
    # real time only: the whole path (sockets, the hub, the drives' compiled plant, our own code)
    # is exercised with the drives disabled before they are enabled, so that a first-cycle
    # hiccup cannot stop a run
    warmup_s: float = Field(0.25, ge=0, le=10, description="SYNC exchanges with the drives disabled before enable")
    # busy-waiting burns the CPU the robot's small computer does not have; SCHED_FIFO
    # (hil.realtime) gives a punctual wake-up without it
    spin_us: int = Field(0, ge=0, le=5000, description="busy-wait this long before each deadline")
    # the interpreter's work of a cycle, compiled, is a fraction of its CPU (docs/performance.md,
    # "Thirteenth round"); any cycle that is not plain still runs in Python, so this is a speed switch
    compiled_cycle: bool = Field(True, description=(
        "real time: a plain cycle (both answers in, nothing else on the bus) as one compiled call where the "
        "link (sprayhub), the controller and numba allow; false: every cycle in Python"))
    # the figures of a run show its last minute; the MCAP file is the full record and the metrics
    # are streamed (spray_hil/streaming.py), so nothing else the loop keeps grows with the run
    trace_window_s: float = Field(60.0, gt=0, le=600, description="the last this many seconds are kept for figures")


class RealtimeConfig(Frozen):
    """``hil.realtime``: settings each HIL process applies to itself at start, where the OS
    permits, reporting the ones it refuses (:mod:`spray_hil.runtime.realtime`)."""

    enabled: bool = Field(True, description="apply the settings below (each one best effort, reported)")
    priority: int = Field(50, ge=0, le=99, description="SCHED_FIFO priority; 0 keeps the normal scheduler")
    cpus: tuple[int, ...] = Field((), description="CPU affinity; empty keeps the OS's choice")
    lock_memory: bool = Field(True, description="mlockall(MCL_CURRENT | MCL_FUTURE)")
    gc: Literal["freeze", "disable", "default"] = Field(
        "freeze", description="garbage collector during the run: freeze start-up objects, disable, or leave it"
    )
    blas_threads: int = Field(
        1, ge=0, le=1024, description="native thread pools (OpenBLAS, OpenMP) limited to this many threads; 0 leaves them"
    )

    @field_validator("cpus")
    @classmethod
    def _cpus(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if any(c < 0 for c in value):
            raise ValueError(f"cpus {list(value)} must be CPU numbers >= 0")
        return value


# ------------------------------------------------------------------ telemetry

_PREFIX_RE: Final = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")
_ENDPOINT_RE: Final = re.compile(r"^[a-z0-9]+/\S+$")
_CONFIG_KEY_RE: Final = re.compile(r"^[A-Za-z0-9_]+(/[A-Za-z0-9_]+)*$")


class TelemetryConfig(Frozen):
    """Telemetry settings (the ``telemetry:`` section of a run configuration)."""

    enabled: bool = True
    rate_hz: float = Field(50.0, gt=0, le=100_000, description="publish rate, decimated from the loop")
    key_prefix: str = "spray_hil"
    mode: Literal["peer", "client"] = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    zenoh_config_file: Path | None = Field(
        None, description="a user's Zenoh json5 config, used as is (our defaults then do not apply)"
    )
    zenoh_overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="Zenoh config keys ('/'-separated, e.g. 'listen/endpoints', "
                    "'transport/link/tls/root_ca_certificate') set on top of the file or our defaults")
    queue_size: int = Field(64, ge=1, le=1_000_000)
    max_delay_s: float = Field(
        0.06, ge=0, le=10,
        description="the longest a sample waits before the publishing thread puts it: the thread wakes once per "
                    "this many samples' worth (each keeps its own timestamp), not once per sample, which saves the "
                    "controller's process a wake-up's CPU per sample; 0: every sample at once. Faults go out at once")

    @field_validator("key_prefix")
    @classmethod
    def _prefix(cls, value: str) -> str:
        if not _PREFIX_RE.match(value):
            raise ValueError(
                f"key_prefix {value!r} must be '/'-separated chunks of letters, digits, '_' or '-'"
            )
        return value

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for endpoint in value:
            if not _ENDPOINT_RE.match(endpoint):
                raise ValueError(f"endpoint {endpoint!r} is not of the form proto/address, "
                                 "e.g. tcp/127.0.0.1:7447")
        return value

    @field_validator("zenoh_overrides")
    @classmethod
    def _overrides(cls, value: dict[str, Any]) -> dict[str, Any]:
        for key, item in value.items():
            if not _CONFIG_KEY_RE.match(key):
                raise ValueError(f"zenoh_overrides key {key!r} is not a '/'-separated Zenoh config path")
            try:
                json.dumps(item, allow_nan=False)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"zenoh_overrides[{key!r}] is not a JSON value: {exc}") from exc
        return value

    @model_validator(mode="after")
    def _client_connects(self) -> TelemetryConfig:
        if self.mode == "client" and not self.connect and self.zenoh_config_file is None:
            raise ValueError("mode 'client' needs at least one connect endpoint")
        return self


# ------------------------------------------------------------------- recorder


class RecorderConfig(Frozen):
    """The MCAP flight record."""

    enabled: bool = True
    path: str | None = Field(None, description="MCAP file; default out/<command>/<robot>-<time>.mcap")
    queue_size: int = Field(65536, ge=16)


# ----------------------------------------------------------------- the section


class HilConfig(Frozen):
    """Everything a run on a CAN bus needs beyond the physics and the controller.

    ``protocol.voltage_limit_v`` (unless given) and ``drive_logic.supply_voltage_v`` are the
    drives' supply, derived from ``drive.supply_voltage_v`` by :class:`spray_hil.config.Config`.
    """

    transport: TransportConfig = TransportConfig()
    protocol: ProtocolConfig = ProtocolConfig()
    drive_logic: DriveLogicConfig = DriveLogicConfig()
    loop: LoopConfig = LoopConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    recorder: RecorderConfig = RecorderConfig()
    realtime: RealtimeConfig = RealtimeConfig()
    cia402: Cia402Config = Cia402Config()  # used by the cia402 driver and drive family
