"""spray-hil: smooth sliding mode control for a greenhouse spraying robot.

The top-level modules of this package are pure (no I/O): kinematics, plant,
control laws, trajectories, disturbances and the CAN frame codec. Everything
that touches a bus, a socket or a file lives in :mod:`spray_hil.runtime`,
:mod:`drivers` and :mod:`virtual_bus`.
"""

from spray_hil.errors import (
    BusError,
    ConfigError,
    DriveFaultError,
    FrameError,
    SprayHilError,
    TimeoutError_,
)

__all__ = [
    "BusError",
    "ConfigError",
    "DriveFaultError",
    "FrameError",
    "SprayHilError",
    "TimeoutError_",
]
__version__ = "0.1.0"
