"""Drive adapters: the :class:`~drivers.base.DrivePair` interface and its CAN implementation.

python-can is imported only by :mod:`drivers.can_drive` and :mod:`drivers.transport`;
importing this package (or :mod:`drivers.base`) does not pull it in.
"""

from drivers.base import (
    DriveAction,
    DriveHealth,
    DrivePair,
    NodeHealth,
    WheelCommand,
    WheelFeedback,
)

__all__ = ["DriveAction", "DriveHealth", "DrivePair", "NodeHealth", "WheelCommand", "WheelFeedback"]
