"""The sampled-data interface every per-wheel control law implements.

A law sees only what a real controller has: the reference motion of its motor
and the observer's estimate, both at the instant its output will take effect
(one control period after the measurement, see :mod:`spray_hil.controller`).
It returns a voltage; saturation is applied by the caller, which reports the
voltage actually sent back through :meth:`WheelLaw.applied` (anti-windup).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

from spray_hil.config import ControllerConfig
from spray_hil.observer import WheelEstimate, WheelModel


@dataclass(frozen=True, slots=True)
class WheelReference:
    """Desired motor motion θd and its first three derivatives (rad, rad/s, rad/s², rad/s³)."""

    angle_rad: float
    rate_rad_s: float
    accel_rad_s2: float
    jerk_rad_s3: float


@dataclass(frozen=True, slots=True)
class LawOutput:
    voltage_v: float
    sliding_s: float  # the law's sliding variable (rad/s²), or NaN-free 0.0 for laws without one


class WheelLaw(ABC):
    """One drive's control law: ``voltage(ref, est) -> LawOutput``; state kept inside."""

    kind: ClassVar[str]

    def __init__(self, model: WheelModel, cfg: ControllerConfig) -> None:
        self.model = model
        self.cfg = cfg

    @abstractmethod
    def voltage(self, ref: WheelReference, est: WheelEstimate) -> LawOutput:
        """Voltage to hold over the next period (before saturation)."""

    def applied(self, voltage_v: float) -> None:  # noqa: B027 - optional hook
        """The voltage actually sent after saturation (laws with integrators use it)."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget internal state (a new run or a re-enable)."""

    def get_state(self) -> tuple[float, ...]:
        """Internal state as a vector (integrators, filters); empty for static laws.

        :mod:`spray_hil.analysis` perturbs it to linearize the closed loop.
        """
        return ()

    def set_state(self, state: tuple[float, ...]) -> None:  # noqa: B027 - optional hook
        """Restore a vector returned by :meth:`get_state`."""


def errors(ref: WheelReference, est: WheelEstimate) -> tuple[float, float, float]:
    """(e, ė, ë) with e = θd − θ (eq. 18)."""
    return (
        ref.angle_rad - est.angle_rad,
        ref.rate_rad_s - est.speed_rad_s,
        ref.accel_rad_s2 - est.accel_rad_s2,
    )
