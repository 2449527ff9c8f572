"""Fixtures for the driver tests; the fakes live in drive_fakes.py."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import can
import pytest
from drive_fakes import FakeDrives, Rig, unique_channel

from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drive_logic import DriveLogicConfig
from spray_hil.frames import CanFrame
from spray_hil.protocol import ProtocolConfig


@pytest.fixture
def protocol() -> ProtocolConfig:
    return ProtocolConfig()


@pytest.fixture
def make_rig(protocol: ProtocolConfig) -> Iterator[Callable[..., Rig]]:
    made: list[Rig] = []

    def make(
        logic: DriveLogicConfig | None = None,
        start_counts: tuple[int, int] = (0, 0),
        counts_per_cycle: tuple[int, int] = (7, -5),
        cfg: ProtocolConfig = protocol,
    ) -> Rig:
        channel = unique_channel()
        logic = logic or DriveLogicConfig(watchdog_timeout_ns=5_000_000_000, heartbeat_period_ns=20_000_000)
        drives = FakeDrives(channel, cfg, logic, start_counts, counts_per_cycle)
        taps: list[tuple[str, CanFrame]] = []
        bus = can.Bus(interface="virtual", channel=channel)
        driver = CanDrivePair(bus, cfg, on_frame=lambda d, f: taps.append((d, f)))
        rig = Rig(driver, drives, taps)
        made.append(rig)
        return rig

    yield make
    for rig in made:
        rig.driver.close()
        rig.drives.close()
