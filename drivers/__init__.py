"""Drive adapters: the :class:`~spray_hil.drivers.base.DrivePair` interface and its CAN implementation.

python-can is imported only by :mod:`spray_hil.drivers.can_drive` and :mod:`spray_hil.drivers.transport`;
importing this package (or :mod:`spray_hil.drivers.base`) does not pull it in.
"""

from spray_hil.drivers.base import (
    DriveAction,
    DriveHealth,
    DrivePair,
    NodeHealth,
    WheelCommand,
    WheelFeedback,
)

__all__ = ["DriveAction", "DriveHealth", "DrivePair", "NodeHealth", "WheelCommand", "WheelFeedback"]
