"""The cia402 driver against the virtual CiA 402 pair, in process over python-can's virtual bus."""

from __future__ import annotations

import itertools
import threading
from collections.abc import Iterator
from typing import Any

import can
import pytest

from spray_hil.cia402 import EMCY_OVERCURRENT
from spray_hil.config import Config, resolve_config
from spray_hil.drivers.base import WheelCommand
from spray_hil.drivers.cia402 import Cia402DrivePair
from spray_hil.errors import ConfigError
from spray_hil.protocol import DriveState
from spray_hil.virtual_bus.cia402_sim import InjectedFault, VirtualCia402Drives

_channels = itertools.count()


@pytest.fixture
def cfg() -> Config:
    return resolve_config("asr-cia402")


def _rig(cfg: Config, **sim_options: Any) -> tuple[VirtualCia402Drives, threading.Thread, str]:
    channel = f"cia402-test-{next(_channels)}"
    sim = VirtualCia402Drives(can.Bus(interface="virtual", channel=channel), cfg, "straight", "lockstep", **sim_options)
    thread = threading.Thread(target=sim.serve, daemon=True)
    thread.start()
    return sim, thread, channel


@pytest.fixture
def rig(cfg: Config) -> Iterator[tuple[VirtualCia402Drives, Cia402DrivePair, list[Any]]]:
    sim, thread, channel = _rig(cfg)
    frames: list[Any] = []
    drives = Cia402DrivePair(can.Bus(interface="virtual", channel=channel), cfg.hil.cia402, motor=cfg.motor,
                             drive=cfg.drive, period_ns=cfg.controller.period_ns, on_frame=lambda d, f: frames.append((d, f)))
    yield sim, drives, frames
    drives.close()
    sim.close()
    thread.join(2)


def test_bring_up_configures_by_sdo_and_reaches_operation_enabled(rig: Any) -> None:
    sim, drives, frames = rig
    assert drives.rated_torque_n_m == (0.074, 0.074) and drives.rated_current_a == (2.9, 2.9)
    drives.enable()
    assert sim.summary()["states"] == ["OPERATION ENABLED", "OPERATION ENABLED"]
    sent = [(f.arbitration_id, f.data) for d, f in frames if d == "tx"]
    assert (0x000, bytes([0x82, 1])) in sent and (0x000, bytes([0x01, 2])) in sent  # reset communication, start
    sdo = [data for cob, data in sent if cob == 0x601]
    written = {int.from_bytes(d[1:3], "little") for d in sdo if d[0] & 0xE0 == 0x20}
    assert {0x1006, 0x1017, 0x1016, 0x6007, 0x6075, 0x6072, 0x6060, 0x6040, 0x1400, 0x1600, 0x1800, 0x1A00} <= written
    for k in range(100):
        fb = drives.cycle(WheelCommand(6.0, 6.0), k, 1_000_000_000)
    assert fb.drive_state == (DriveState.ENABLED, DriveState.ENABLED)
    assert min(fb.counts) > 1000 and min(fb.current_a) > 0.1  # the wheels turn forward on a positive torque
    assert sim.nodes[0].target_raw > 0
    drives.disable()
    assert sim.summary()["states"] == ["SWITCH ON DISABLED", "SWITCH ON DISABLED"]


def test_a_node_without_the_mode_is_refused_before_anything_is_enabled(cfg: Config) -> None:
    sim, thread, channel = _rig(cfg, supported_modes=0x100)  # CSV only
    try:
        with pytest.raises(ConfigError, match=r"left drive \(node 1\) does not support CST .*0x00000100; nothing was enabled"):
            Cia402DrivePair(can.Bus(interface="virtual", channel=channel), cfg.hil.cia402, motor=cfg.motor,
                            drive=cfg.drive, period_ns=cfg.controller.period_ns)
        assert sim.summary()["states"] == ["SWITCH ON DISABLED", "SWITCH ON DISABLED"]
        assert all(n.mode == 0 for n in sim.nodes)
    finally:
        sim.close()
        thread.join(2)


def test_emcy_becomes_a_fault_with_its_code_and_a_fault_reset_clears_it(cfg: Config) -> None:
    sim, thread, channel = _rig(cfg)
    drives = Cia402DrivePair(can.Bus(interface="virtual", channel=channel), cfg.hil.cia402, motor=cfg.motor,
                             drive=cfg.drive, period_ns=cfg.controller.period_ns)
    try:
        drives.enable()
        drives.cycle(WheelCommand(3.0, 3.0), 0, 1_000_000_000)
        sim._injected.append(InjectedFault(2, 0.0, EMCY_OVERCURRENT))
        for k in range(1, 50):
            fb = drives.cycle(WheelCommand(3.0, 3.0), k, 1_000_000_000)
            if fb.drive_state[1] is DriveState.FAULT:
                break
        assert fb.drive_state == (DriveState.ENABLED, DriveState.FAULT)
        assert fb.fault_flags[1] >> 8 == EMCY_OVERCURRENT and drives.emcy_codes() == {2: EMCY_OVERCURRENT}
        assert drives.error_register(1) & 0x03 == 0x03  # generic + current
        assert sim.nodes[1].voltage_v == 0.0
        drives.clear_fault()
        assert drives.emcy_codes() == {} and sim.nodes[1].sm.error_code == 0
    finally:
        drives.close()
        sim.close()
        thread.join(2)
