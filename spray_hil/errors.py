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
