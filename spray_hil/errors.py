"""One root error type for everything spray-hil raises on purpose.

Library exceptions (python-can, zenoh, mcap, yaml, pydantic) are wrapped at the
edge with ``raise ... from`` so that callers need to catch only these.
"""

from __future__ import annotations


class SprayHilError(Exception):
    """Root of every error spray-hil raises deliberately."""


class ConfigError(SprayHilError):
    """A configuration file or value is invalid; the message names file, field and reason."""


class BusError(SprayHilError):
    """The CAN bus (or the link to it) failed or is unreachable."""


class TimeoutError_(SprayHilError):
    """Something expected (feedback, heartbeat, a reply) did not arrive in time."""


class DriveFaultError(SprayHilError):
    """A drive reported a fault, or the controller declared one (safe state entered)."""


class FrameError(SprayHilError):
    """A CAN frame could not be decoded or failed validation (DLC, CRC, alive counter, range)."""


class SafetyStop(DriveFaultError):
    """The control loop detected a condition that ends the run in the safe state.

    Raised where the condition is detected and caught in one place, the loop's
    safe stop (zero volts, drives disabled, the reason recorded); the loop then
    raises it on to its caller. ``code`` names the check (``startup``,
    ``feedback_timeout``, ``bus_lost``, ``drive_fault``, ``controller``,
    ``overrun``), ``reason`` says what was seen, ``t_ns`` is when (monotonic ns).
    """

    def __init__(self, code: str, reason: str, t_ns: int) -> None:
        super().__init__(reason)
        self.code, self.reason, self.t_ns = code, reason, t_ns

    def __reduce__(self) -> tuple[type[SafetyStop], tuple[str, str, int]]:
        # the default reduce would rebuild it from args = (reason,) alone
        return type(self), (self.code, self.reason, self.t_ns)
