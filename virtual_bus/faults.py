"""Seeded, reproducible fault scripts for the virtual CAN bus and the virtual drives.

A :class:`FaultScript` is a frozen pydantic model, normally loaded from YAML with
:func:`load_fault_script`.  Bus-level faults (latency/jitter, drops, duplicates,
reordering, injected error frames, bus-off episodes) are applied by the socketcand
hub through a :class:`FaultInjector`; drive-level faults (``drive_silent``,
``encoder_glitch``) are data only, for the drive simulator to consume.

Times in the YAML are seconds since the hub (or drive simulator) started
(``start_s``, ``stop_s``, ``duration_s``, ``at_s``); the programmatic queries take
integer nanoseconds (``t_ns``).  Every bus-level rule may be narrowed by ``channel``,
a CAN id range (``ids``) and a time window (``start_s`` inclusive, ``stop_s``
exclusive, ``null`` = forever).

Reproducibility: each fault kind draws from its own ``random.Random`` stream seeded
with ``f"{seed}/{channel}/{kind}"`` (string seeds hash with SHA-512, so streams are
identical across processes and runs).  The same script and the same frame sequence
therefore give the same drops, duplicates, delays and reorderings; enabling one
kind does not perturb another kind's decisions.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Self

from pydantic import BeforeValidator, Field, model_validator

from spray_hil.config import Frozen, parse_config

NS_PER_S = 1_000_000_000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF

#: Linux ``can/error.h`` error classes (the id of an error frame), by name.
ERROR_CLASSES: dict[str, int] = {
    "tx_timeout": 0x001,
    "lost_arbitration": 0x002,
    "controller": 0x004,
    "protocol": 0x008,
    "transceiver": 0x010,
    "ack": 0x020,
    "bus_off": 0x040,
    "bus_error": 0x080,
    "restarted": 0x100,
}
ErrorClassName = Literal[
    "tx_timeout", "lost_arbitration", "controller", "protocol", "transceiver",
    "ack", "bus_off", "bus_error", "restarted",
]


def _int_or_hex(value: Any) -> Any:
    """Accept ``0x181`` written as a string (quoted YAML) as well as a plain int."""
    if isinstance(value, str):
        try:
            return int(value.strip(), 0)
        except ValueError:
            return value  # let pydantic report it with the field name
    return value


CanId = Annotated[int, BeforeValidator(_int_or_hex), Field(ge=0, le=CAN_EFF_MASK)]
Probability = Annotated[float, Field(ge=0.0, le=1.0)]
NonNegSeconds = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
PosSeconds = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NodeId = Annotated[int, Field(ge=0, le=255)]


def _s_to_ns(seconds: float) -> int:
    return round(seconds * NS_PER_S)


class IdRange(Frozen):
    """Inclusive CAN id range; ``extended`` None matches both id formats."""

    min: CanId = 0
    max: CanId = CAN_EFF_MASK
    extended: bool | None = None

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.min > self.max:
            raise ValueError(f"min (0x{self.min:X}) must not exceed max (0x{self.max:X})")
        return self

    def matches(self, can_id: int, extended: bool) -> bool:
        if self.extended is not None and self.extended != extended:
            return False
        return self.min <= can_id <= self.max


class _Window(Frozen):
    """Time window ``[start_s, stop_s)`` and channel a rule is active on."""

    channel: str | None = None
    start_s: NonNegSeconds = 0.0
    stop_s: PosSeconds | None = None

    @model_validator(mode="after")
    def _window_ordered(self) -> Self:
        if self.stop_s is not None and self.stop_s <= self.start_s:
            raise ValueError(f"stop_s ({self.stop_s}) must be greater than start_s ({self.start_s})")
        return self

    def active(self, t_ns: int) -> bool:
        if t_ns < _s_to_ns(self.start_s):
            return False
        return self.stop_s is None or t_ns < _s_to_ns(self.stop_s)


class _Scoped(_Window):
    ids: IdRange | None = None

    def applies(self, can_id: int, extended: bool, t_ns: int) -> bool:
        if self.ids is not None and not self.ids.matches(can_id, extended):
            return False
        return self.active(t_ns)


class NormalJitter(Frozen):
    """Zero-mean normal jitter; the total latency is clipped at zero."""

    kind: Literal["normal"]
    std_s: NonNegSeconds


class UniformJitter(Frozen):
    kind: Literal["uniform"]
    low_s: NonNegSeconds = 0.0
    high_s: NonNegSeconds

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.high_s < self.low_s:
            raise ValueError(f"high_s ({self.high_s}) must not be below low_s ({self.low_s})")
        return self


class ExponentialJitter(Frozen):
    kind: Literal["exponential"]
    mean_s: PosSeconds


Jitter = Annotated[NormalJitter | UniformJitter | ExponentialJitter, Field(discriminator="kind")]


class LatencyFault(_Scoped):
    """Extra delivery delay: ``constant_s`` plus a jitter sample.  Delivery stays FIFO."""

    constant_s: NonNegSeconds = 0.0
    jitter: Jitter | None = None

    def sample_ns(self, rng: random.Random) -> int:
        extra = 0.0
        if isinstance(self.jitter, NormalJitter):
            extra = rng.gauss(0.0, self.jitter.std_s)
        elif isinstance(self.jitter, UniformJitter):
            extra = rng.uniform(self.jitter.low_s, self.jitter.high_s)
        elif isinstance(self.jitter, ExponentialJitter):
            extra = rng.expovariate(1.0 / self.jitter.mean_s)
        return _s_to_ns(self.constant_s + extra)


class DropFault(_Scoped):
    probability: Probability


class DuplicateFault(_Scoped):
    """The frame is delivered twice (e.g. a retransmission after a local error)."""

    probability: Probability


class ReorderFault(_Scoped):
    """The frame is held back until 1..``window`` later frames passed (or ``max_hold_s``)."""

    probability: Probability
    window: Annotated[int, Field(ge=1, le=1000)] = 1
    max_hold_s: PosSeconds = 0.05


class ErrorFrameFault(_Window):
    """Error frames of ``error_class`` at Poisson-distributed times, ``rate_hz`` on average."""

    rate_hz: Annotated[float, Field(gt=0.0, le=100_000.0)]
    error_class: ErrorClassName = "protocol"


class _Episode(Frozen):
    start_s: NonNegSeconds
    duration_s: PosSeconds

    @property
    def start_ns(self) -> int:
        return _s_to_ns(self.start_s)

    @property
    def stop_ns(self) -> int:
        return _s_to_ns(self.start_s + self.duration_s)


class BusOffEpisode(_Episode):
    """Nothing is delivered; clients get a bus-off error frame at the start and every
    ``error_interval_s``, and a ``restarted`` error frame at the end."""

    channel: str | None = None
    error_interval_s: PosSeconds = 0.1


class DriveSilent(_Episode):
    """The drive with CAN node id ``node`` sends nothing for ``duration_s``."""

    node: NodeId


class EncoderGlitch(Frozen):
    """The encoder count of drive ``node`` jumps by ``jump_counts`` at ``at_s``."""

    node: NodeId
    at_s: NonNegSeconds
    jump_counts: int

    @model_validator(mode="after")
    def _nonzero(self) -> Self:
        if self.jump_counts == 0:
            raise ValueError("jump_counts must be non-zero (a zero jump is no glitch)")
        return self

    @property
    def at_ns(self) -> int:
        return _s_to_ns(self.at_s)


class FaultScript(Frozen):
    """All faults of one run.  The default instance injects nothing."""

    description: str = ""
    seed: Annotated[int, Field(ge=0)] = 0
    latency: tuple[LatencyFault, ...] = ()
    drop: tuple[DropFault, ...] = ()
    duplicate: tuple[DuplicateFault, ...] = ()
    reorder: tuple[ReorderFault, ...] = ()
    error_frames: tuple[ErrorFrameFault, ...] = ()
    bus_off: tuple[BusOffEpisode, ...] = ()
    drive_silent: tuple[DriveSilent, ...] = ()
    encoder_glitch: tuple[EncoderGlitch, ...] = ()

    @property
    def has_bus_faults(self) -> bool:
        return any((self.latency, self.drop, self.duplicate, self.reorder, self.error_frames, self.bus_off))

    def drive_silent_for(self, node: int) -> tuple[DriveSilent, ...]:
        return tuple(sorted((e for e in self.drive_silent if e.node == node), key=lambda e: e.start_s))

    def is_drive_silent(self, node: int, t_ns: int) -> bool:
        return any(e.start_ns <= t_ns < e.stop_ns for e in self.drive_silent if e.node == node)

    def encoder_glitches_for(self, node: int) -> tuple[EncoderGlitch, ...]:
        return tuple(sorted((g for g in self.encoder_glitch if g.node == node), key=lambda g: g.at_s))

    @classmethod
    def from_yaml_text(cls, text: str, source: str = "<string>") -> FaultScript:
        """Parse YAML text; every failure is a ConfigError naming ``source``, field and reason."""
        script: FaultScript = parse_config(text, source, cls)
        return script

    @classmethod
    def from_yaml(cls, path: str | Path) -> FaultScript:
        return load_fault_script(path)


def load_fault_script(path: str | Path) -> FaultScript:
    """Read and validate a fault script (a YAML file or a built-in name such as
    ``realistic``); every failure is a ConfigError naming the file."""
    from spray_hil.resources import fault_script_source

    text, source = fault_script_source(path)
    return FaultScript.from_yaml_text(text, source)


@dataclass(frozen=True, slots=True)
class FrameFate:
    """What the bus does with one frame: one delay per delivered copy (empty = dropped)."""

    delays_ns: tuple[int, ...]
    dropped: bool = False
    duplicated: bool = False


_UNTOUCHED = FrameFate(delays_ns=(0,))


class FaultInjector:
    """Seeded per-channel decisions.  Pure: no clock, no I/O; the hub passes ``t_ns``."""

    def __init__(self, script: FaultScript, channel: str) -> None:
        def mine(rules: tuple[Any, ...]) -> tuple[Any, ...]:
            return tuple(r for r in rules if r.channel is None or r.channel == channel)

        self.script = script
        self.channel = channel
        self.latency: tuple[LatencyFault, ...] = mine(script.latency)
        self.drop: tuple[DropFault, ...] = mine(script.drop)
        self.duplicate: tuple[DuplicateFault, ...] = mine(script.duplicate)
        self.reorder_rules: tuple[ReorderFault, ...] = mine(script.reorder)
        self.error_frames: tuple[ErrorFrameFault, ...] = mine(script.error_frames)
        self.bus_off_episodes: tuple[BusOffEpisode, ...] = mine(script.bus_off)
        self._per_frame = bool(self.latency or self.drop or self.duplicate)
        self._rng = {
            kind: random.Random(f"{script.seed}/{channel}/{kind}")
            for kind in ("latency", "drop", "duplicate", "reorder", "error_frames")
        }

    def in_bus_off(self, t_ns: int) -> bool:
        return any(e.start_ns <= t_ns < e.stop_ns for e in self.bus_off_episodes)

    def fate(self, can_id: int, extended: bool, t_ns: int) -> FrameFate:
        if not self._per_frame:
            return _UNTOUCHED
        rng = self._rng["drop"]
        dropped = False
        for rule in self.drop:
            # One draw per applicable rule, whatever the outcome, keeps the stream aligned.
            if rule.applies(can_id, extended, t_ns) and rng.random() < rule.probability:
                dropped = True
        if dropped:
            return FrameFate(delays_ns=(), dropped=True)
        copies = 1
        rng = self._rng["duplicate"]
        for rule in self.duplicate:
            if rule.applies(can_id, extended, t_ns) and rng.random() < rule.probability:
                copies = 2
        delays = tuple(self._latency_ns(can_id, extended, t_ns) for _ in range(copies))
        return FrameFate(delays_ns=delays, duplicated=copies > 1)

    def _latency_ns(self, can_id: int, extended: bool, t_ns: int) -> int:
        rng = self._rng["latency"]
        total = sum(r.sample_ns(rng) for r in self.latency if r.applies(can_id, extended, t_ns))
        return max(0, total)

    def reorder(self, can_id: int, extended: bool, t_ns: int) -> tuple[int, int] | None:
        """``(frames_to_wait, max_hold_ns)`` if this frame is to be held back, else None."""
        rng = self._rng["reorder"]
        for rule in self.reorder_rules:
            if rule.applies(can_id, extended, t_ns) and rng.random() < rule.probability:
                return rng.randint(1, rule.window), _s_to_ns(rule.max_hold_s)
        return None

    def next_error_frame_ns(self, rule: ErrorFrameFault, after_ns: int) -> int | None:
        """Time of the rule's next error frame strictly after ``after_ns``, None if past its window."""
        start_ns = max(after_ns, _s_to_ns(rule.start_s))
        # The Poisson process is memoryless, so restarting it at the window start is exact.
        t_ns = start_ns + max(1, _s_to_ns(self._rng["error_frames"].expovariate(rule.rate_hz)))
        if rule.stop_s is not None and t_ns >= _s_to_ns(rule.stop_s):
            return None
        return t_ns
