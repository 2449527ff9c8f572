"""The drive-pair interface the controller talks to.

Like python-can's ``BusABC``: :class:`DrivePair` owns the public behaviour
(argument checks, lifecycle, encoder unwrapping, error wrapping) and a backend
implements a small internal surface (``_control``, ``_send_cycle``, ``_collect``,
``_health``, ``_shutdown``).

A control cycle's bus I/O is one :meth:`DrivePair.cycle` (send, then wait for the
answers), or split in two where the loop computes between them, as ros2_control's
``read()``/``write()``: :meth:`~DrivePair.collect` the answers to the last SYNC, compute,
then :meth:`~DrivePair.send_cycle` the command and the next SYNC. The real-time loop does
the latter: it wakes once a period, when the answers are already in.
"""

from __future__ import annotations

import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from types import MappingProxyType, TracebackType
from typing import TYPE_CHECKING, Any, Self

from spray_hil.counters import sign_extend, unwrap_counts
from spray_hil.errors import BusError, ConfigError
from spray_hil.protocol import DriveState, FaultFlags, Heartbeat

if TYPE_CHECKING:
    from spray_hil.drivers.transport import TransportConfig
    from spray_hil.protocol import ProtocolConfig


class DriveAction(Enum):
    ENABLE = "enable"
    DISABLE = "disable"
    CLEAR_FAULT = "clear_fault"
    ESTOP = "estop"


# The three below are built every control cycle: their __init__ sets the slots directly, where the
# generated frozen one goes through object.__setattr__ per field at twice the cost or more


@dataclass(frozen=True, slots=True, init=False)
class WheelCommand:
    """Terminal voltages for the next control period. ``enable=False`` keeps the drives'
    watchdogs fed while requesting 0 V."""

    left_v: float
    right_v: float
    enable: bool

    def __init__(self, left_v: float, right_v: float, enable: bool = True) -> None:
        s0, s1, s2 = _set_command
        s0(self, left_v)
        s1(self, right_v)
        s2(self, enable)


@dataclass(frozen=True, slots=True, init=False)
class RawWheelFeedback:
    """What a backend returns from one exchange (counts still wrapping)."""

    cycle: int
    raw_counts: tuple[int, int]
    current_a: tuple[float, float]
    drive_state: tuple[DriveState, DriveState]
    fault_flags: tuple[int, int]
    cmd_fresh: tuple[bool, bool]
    sync_sent_ns: int
    received_ns: int

    def __init__(self, cycle: int, raw_counts: tuple[int, int], current_a: tuple[float, float],
                 drive_state: tuple[DriveState, DriveState], fault_flags: tuple[int, int],
                 cmd_fresh: tuple[bool, bool], sync_sent_ns: int, received_ns: int) -> None:
        s0, s1, s2, s3, s4, s5, s6, s7 = _set_raw_feedback
        s0(self, cycle)
        s1(self, raw_counts)
        s2(self, current_a)
        s3(self, drive_state)
        s4(self, fault_flags)
        s5(self, cmd_fresh)
        s6(self, sync_sent_ns)
        s7(self, received_ns)


@dataclass(frozen=True, slots=True, init=False)
class WheelFeedback:
    """Both drives' samples for one SYNC.

    ``counts`` are continuous motor-shaft encoder counts (never jump at the
    register wrap); ``raw_counts`` the register values. ``fault_flags`` come
    from each drive's latest heartbeat (0 before the first one).
    ``sync_sent_ns`` is taken just before SYNC is handed to the bus,
    ``received_ns`` when the second feedback frame arrived (driver clock; the bus's own
    arrival stamp where it has one, else when it was read).
    """

    cycle: int
    counts: tuple[int, int]
    raw_counts: tuple[int, int]
    current_a: tuple[float, float]
    drive_state: tuple[DriveState, DriveState]
    fault_flags: tuple[int, int]
    sync_sent_ns: int
    received_ns: int
    cmd_fresh: tuple[bool, bool]

    def __init__(self, cycle: int, counts: tuple[int, int], raw_counts: tuple[int, int], current_a: tuple[float, float],
                 drive_state: tuple[DriveState, DriveState], fault_flags: tuple[int, int], sync_sent_ns: int,
                 received_ns: int, cmd_fresh: tuple[bool, bool] = (False, False)) -> None:
        s0, s1, s2, s3, s4, s5, s6, s7, s8 = _set_feedback
        s0(self, cycle)
        s1(self, counts)
        s2(self, raw_counts)
        s3(self, current_a)
        s4(self, drive_state)
        s5(self, fault_flags)
        s6(self, sync_sent_ns)
        s7(self, received_ns)
        s8(self, cmd_fresh)


_set_command, _set_raw_feedback, _set_feedback = (
    tuple(cls.__dict__[name].__set__ for name in cls.__slots__) for cls in (WheelCommand, RawWheelFeedback, WheelFeedback))


@dataclass(frozen=True, slots=True)
class NodeHealth:
    node_id: int
    last_heartbeat: Heartbeat | None
    heartbeat_age_ns: int | None  # None before the first heartbeat
    heartbeat_alive: bool  # a heartbeat arrived within the heartbeat timeout
    feedback_age_ns: int | None

    @property
    def state(self) -> DriveState | None:
        return None if self.last_heartbeat is None else self.last_heartbeat.state

    @property
    def faults(self) -> FaultFlags:
        return FaultFlags.NONE if self.last_heartbeat is None else self.last_heartbeat.faults


@dataclass(frozen=True, slots=True)
class DriveHealth:
    """Snapshot of the link and both drives. ``rejected`` counts frames this driver
    refused, by reason (codec reasons plus ``stale_feedback``/``duplicate_feedback``);
    each drive's own count is in its heartbeat."""

    link_up: bool
    nodes: tuple[NodeHealth, NodeHealth]
    rejected: Mapping[str, int] = field(default_factory=lambda: MappingProxyType({}))
    timeouts: int = 0
    cycles: int = 0
    link_error: str | None = None


class CountUnwrapper:
    """Turns a wrapping ``width``-bit counter into a continuous count (first sample sign-extended)."""

    __slots__ = ("_width", "_raw", "_total", "_modulus", "_half")

    def __init__(self, width: int) -> None:
        unwrap_counts(0, 0, width)  # its check of the width
        self._width = width
        self._raw: int | None = None
        self._total = 0
        self._modulus, self._half = 1 << width, 1 << (width - 1)

    def update(self, raw: int) -> int:
        last = self._raw
        if last is None:
            self._total = sign_extend(raw, self._width)
        else:
            # unwrap_counts(last, raw, width), inline: twice every control cycle
            delta = (raw - last) % self._modulus
            self._total += delta - self._modulus if delta >= self._half else delta
        self._raw = raw
        return self._total


class DrivePair(ABC):
    """Two wheel drives (left, right) driven in lock-step with the control loop."""

    def __init__(self, counts_width_bits: int = 32) -> None:
        self._closed = False
        self._close_lock = threading.Lock()
        self._unwrap = (CountUnwrapper(counts_width_bits), CountUnwrapper(counts_width_bits))

    @classmethod
    def open(cls, *, transport: TransportConfig, protocol: ProtocolConfig, **options: Any) -> Self:
        """Construct a driver from configuration (the registry's common factory).

        A drive family that can only be built in code (a test fake, say) keeps this default,
        which tells a user who named it in a config file why it cannot be used there.
        """
        raise ConfigError(
            f"hil.loop.driver: {cls.__name__} cannot be opened from a configuration "
            f"(it defines no open(transport=, protocol=) factory)"
        )

    # ---------------------------------------------------------- lifecycle
    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise BusError(f"{type(self).__name__}.{what}() on a closed driver")

    # ------------------------------------------------------------ control
    def enable(self) -> None:
        self._check_open("enable")
        self._control(DriveAction.ENABLE)

    def disable(self) -> None:
        self._check_open("disable")
        self._control(DriveAction.DISABLE)

    def clear_fault(self) -> None:
        self._check_open("clear_fault")
        self._control(DriveAction.CLEAR_FAULT)

    def estop(self) -> None:
        self._check_open("estop")
        self._control(DriveAction.ESTOP)

    def cycle(self, command: WheelCommand | None, cycle_index: int, timeout_ns: int) -> WheelFeedback:
        """One control cycle: send ``command`` (None: send none), SYNC(cycle_index), and
        return both drives' feedback for it.

        Raises ``TimeoutError_`` if a feedback is missing after ``timeout_ns`` and
        ``BusError`` if the link is gone.
        """
        if type(timeout_ns) is not int or timeout_ns <= 0:
            self._check_cycle_args(cycle_index, timeout_ns)
        start_ns = self._now_ns()
        self.send_cycle(command, cycle_index)
        return self.collect(cycle_index, max(1, start_ns + timeout_ns - self._now_ns()))

    def send_cycle(self, command: WheelCommand | None, cycle_index: int) -> None:
        """The first half of :meth:`cycle`: ``command`` (None: none), then SYNC(cycle_index); no waiting.

        Its answers are :meth:`collect` ed next (a cycle's; an earlier SYNC's answers are stale by then).
        """
        if self._closed:
            self._check_open("send_cycle")
        # every cycle: the plain case in one test each, the detailed checks (and messages) otherwise
        if command is not None and not (type(command) is WheelCommand and math.isfinite(command.left_v)
                                        and math.isfinite(command.right_v)):
            self._check_command(command)
        if type(cycle_index) is not int or cycle_index < 0:
            self._check_cycle_args(cycle_index, 1)
        self._send_cycle(command, cycle_index)

    def collect(self, cycle_index: int, timeout_ns: int) -> WheelFeedback:
        """The second half of :meth:`cycle`: both drives' feedback for the SYNC(cycle_index) sent last,
        waiting up to ``timeout_ns`` (what is already received is taken first, however late).

        Raises ``TimeoutError_`` if a feedback is missing and ``BusError`` if the link is gone.
        """
        if self._closed:
            self._check_open("collect")
        if type(cycle_index) is not int or cycle_index < 0 or type(timeout_ns) is not int or timeout_ns <= 0:
            self._check_cycle_args(cycle_index, timeout_ns)
        raw = self._collect(cycle_index, timeout_ns)
        unwrap_l, unwrap_r = self._unwrap
        raw_l, raw_r = raw.raw_counts
        counts = (unwrap_l.update(raw_l), unwrap_r.update(raw_r))
        return WheelFeedback(
            cycle=raw.cycle,
            counts=counts,
            raw_counts=raw.raw_counts,
            current_a=raw.current_a,
            drive_state=raw.drive_state,
            fault_flags=raw.fault_flags,
            sync_sent_ns=raw.sync_sent_ns,
            received_ns=raw.received_ns,
            cmd_fresh=raw.cmd_fresh,
        )

    def _now_ns(self) -> int:
        """The driver's clock (monotonic ns); a backend with its own clock overrides it."""
        return time.monotonic_ns()

    @staticmethod
    def _check_command(command: object) -> None:
        if not isinstance(command, WheelCommand):
            raise TypeError(f"command must be a WheelCommand or None, got {type(command).__name__}")
        for name, volts in (("left_v", command.left_v), ("right_v", command.right_v)):
            if not math.isfinite(volts):
                raise ValueError(f"WheelCommand.{name} is {volts}; refusing to send a non-finite voltage")

    @staticmethod
    def _check_cycle_args(cycle_index: object, timeout_ns: object) -> None:
        if isinstance(cycle_index, bool) or not isinstance(cycle_index, int) or cycle_index < 0:
            raise ValueError(f"cycle_index must be a non-negative int, got {cycle_index!r}")
        if isinstance(timeout_ns, bool) or not isinstance(timeout_ns, int) or timeout_ns <= 0:
            raise ValueError(f"timeout_ns must be a positive int, got {timeout_ns!r}")

    def health(self) -> DriveHealth:
        """A consistent snapshot; callable from any thread, also after close."""
        return self._health()

    # ------------------------------------------------------ backend surface
    @abstractmethod
    def _control(self, action: DriveAction) -> None: ...

    @abstractmethod
    def _send_cycle(self, command: WheelCommand | None, cycle_index: int) -> None:
        """Command frames (if any), then SYNC(cycle_index), handed to the bus; remembers when."""

    @abstractmethod
    def _collect(self, cycle_index: int, timeout_ns: int) -> RawWheelFeedback:
        """Both answers to the SYNC(cycle_index) sent last, waiting up to ``timeout_ns``."""

    @abstractmethod
    def _health(self) -> DriveHealth: ...

    @abstractmethod
    def _shutdown(self) -> None: ...
