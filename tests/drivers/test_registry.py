"""Driver registry: built-in, entry points, unknown names."""

from __future__ import annotations

from importlib.metadata import EntryPoint, entry_points

import pytest

from spray_hil.drivers.base import DrivePair
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.registry import ENTRY_POINT_GROUP, DriverRegistry, get_driver_class
from spray_hil.errors import ConfigError


def test_entry_point_group_declares_can() -> None:
    eps = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    assert eps["can"].load() is CanDrivePair


def test_can_resolves_through_entry_point_alone() -> None:
    assert DriverRegistry(builtins={}).get("can") is CanDrivePair


def test_default_lookup_and_unknown_name() -> None:
    assert get_driver_class("can") is CanDrivePair
    with pytest.raises(ConfigError, match=r"unknown driver 'ethercat'; known drivers: .*can"):
        get_driver_class("ethercat")


def test_entry_point_cannot_repoint_builtin() -> None:
    rogue = EntryPoint(name="can", value="builtins:object", group=ENTRY_POINT_GROUP)
    with pytest.raises(ConfigError, match="clashes with built-in"):
        DriverRegistry(entry_point_list=[rogue])


def test_bad_entry_points_are_config_errors() -> None:
    eps = [
        EntryPoint(name="notadriver", value="builtins:int", group=ENTRY_POINT_GROUP),
        EntryPoint(name="missing", value="no_such_module_xyz:Thing", group=ENTRY_POINT_GROUP),
    ]
    reg = DriverRegistry(entry_point_list=eps)
    assert reg.names() == ("can", "missing", "notadriver")
    with pytest.raises(ConfigError, match="not a DrivePair subclass"):
        reg.get("notadriver")
    with pytest.raises(ConfigError, match="cannot be loaded"):
        reg.get("missing")


def test_register_a_class() -> None:
    class Other(CanDrivePair):
        pass

    reg = DriverRegistry(entry_point_list=[])
    reg.register("other", Other)
    assert reg.get("other") is Other and issubclass(reg.get("other"), DrivePair)
    with pytest.raises(ConfigError, match="already registered"):
        reg.register("can", Other)
    with pytest.raises(ConfigError, match="not a DrivePair"):
        reg.register("x", dict)  # type: ignore[arg-type]
