"""The controller's model is driven by the voltage each drive actually applied at each SYNC.

A drive that got no fresh command for a SYNC keeps its previous output (``HELD``); a drive that
is not enabled applies 0 V (``OFF``). The observer must be fed exactly that, never the command
the controller merely sent.
"""

from __future__ import annotations

from typing import Any

from spray_hil.config import load_builtin_config
from spray_hil.controller import DriveOutput, TrackingController
from spray_hil.observer import NOMINAL_INTERVAL
from spray_hil.plant import RobotPlant
from spray_hil.trajectories import make_trajectory


class Spy:
    """An observer wrapper recording the voltages the controller feeds its model."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.updates: list[float] = []
        self.predictions: list[float] = []

    def update(self, counts: int, voltage_v: float, interval: int = NOMINAL_INTERVAL) -> Any:
        self.updates.append(voltage_v)
        return self.inner.update(counts, voltage_v, interval)

    def predict(self, voltage_v: float, interval: int = NOMINAL_INTERVAL) -> Any:
        self.predictions.append(voltage_v)
        return self.inner.predict(voltage_v, interval)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def _rig() -> tuple[TrackingController, RobotPlant, tuple[Spy, Spy]]:
    cfg = load_builtin_config("asr")
    traj = make_trajectory("circle", cfg.scenario)
    plant = RobotPlant(cfg, cfg.disturbance_for("circle"), traj.initial_pose, cfg.controller.period_ns * 1e-9)
    ctrl = TrackingController(cfg, traj, traj.initial_pose)
    ctrl.reset(plant.encoder_counts())
    spies = (Spy(ctrl.observers[0]), Spy(ctrl.observers[1]))
    ctrl.observers = spies  # type: ignore[assignment]
    return ctrl, plant, spies


def test_held_and_off_outputs_drive_the_model_not_the_sent_command() -> None:
    ctrl, plant, (left, right) = _rig()
    period = ctrl.period_ns
    sent = []
    for k in range(40):  # every command latched
        out = ctrl.step(k * period, plant.encoder_counts(), (DriveOutput.LATCHED, DriveOutput.LATCHED))
        sent.append(out.voltage_v)
        plant.step(*(sent[-2] if k else (0.0, 0.0)))
    applied_before = sent[-2]  # what the drives apply over the last period (sent one cycle earlier)
    # SYNC 40: the left drive got no fresh command (it holds), the right one is not enabled
    ctrl.step(40 * period, plant.encoder_counts(), (DriveOutput.HELD, DriveOutput.OFF))
    assert left.predictions[-1] == applied_before[0] != sent[-1][0]
    assert right.predictions[-1] == 0.0 != sent[-1][1]
    # and the next update integrates over that period with the voltage that was applied
    ctrl.step(41 * period, plant.encoder_counts(), (DriveOutput.LATCHED, DriveOutput.LATCHED))
    assert left.updates[-1] == applied_before[0]
    assert right.updates[-1] == 0.0


def test_without_drive_information_the_model_uses_what_was_sent() -> None:
    ctrl, plant, (left, _right) = _rig()
    period = ctrl.period_ns
    outs = [ctrl.step(k * period, plant.encoder_counts()) for k in range(5)]
    # the prediction to the next SYNC uses the command sent in the previous cycle
    assert left.predictions[-1] == outs[-2].voltage_v[0]
