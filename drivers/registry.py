"""Driver name -> DrivePair class: built-ins plus the ``spray_hil.drivers`` entry point group.

A third-party drive adapter registers itself in its own pyproject::

    [project.entry-points."spray_hil.drivers"]
    mydrive = "mypkg.drive:MyDrivePair"
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable, Mapping
from importlib.metadata import EntryPoint, entry_points

from spray_hil.drivers.base import DrivePair
from spray_hil.errors import ConfigError

ENTRY_POINT_GROUP = "spray_hil.drivers"
#: Built-ins as "module:attribute", imported only when asked for.
BUILTIN_DRIVERS: Mapping[str, str] = {"can": "spray_hil.drivers.can_drive:CanDrivePair"}


def _load(name: str, target: str, source: str) -> type[DrivePair]:
    module_name, _, attr = target.partition(":")
    try:
        obj = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"driver {name!r} ({source} {target!r}) cannot be loaded: {exc}") from exc
    if not (isinstance(obj, type) and issubclass(obj, DrivePair)):
        raise ConfigError(f"driver {name!r} ({source} {target!r}) is {obj!r}, not a DrivePair subclass")
    return obj


class DriverRegistry:
    """Resolves driver names. Entry points may add names but not re-point a built-in."""

    def __init__(
        self,
        builtins: Mapping[str, str] = BUILTIN_DRIVERS,
        entry_point_list: Iterable[EntryPoint] | None = None,
    ) -> None:
        self._targets: dict[str, tuple[str, str]] = {n: (t, "built-in") for n, t in builtins.items()}
        self._classes: dict[str, type[DrivePair]] = {}
        eps = entry_points(group=ENTRY_POINT_GROUP) if entry_point_list is None else entry_point_list
        for ep in eps:
            known = self._targets.get(ep.name)
            if known is not None and known[0] != ep.value:
                raise ConfigError(
                    f"entry point {ENTRY_POINT_GROUP}:{ep.name} = {ep.value!r} clashes with {known[1]} {known[0]!r}"
                )
            self._targets.setdefault(ep.name, (ep.value, "entry point"))

    def register(self, name: str, cls: type[DrivePair]) -> None:
        if not (isinstance(cls, type) and issubclass(cls, DrivePair)):
            raise ConfigError(f"driver {name!r}: {cls!r} is not a DrivePair subclass")
        if name in self._targets or name in self._classes:
            raise ConfigError(f"driver name {name!r} is already registered")
        self._classes[name] = cls

    def names(self) -> tuple[str, ...]:
        return tuple(sorted({*self._targets, *self._classes}))

    def get(self, name: str) -> type[DrivePair]:
        if name in self._classes:
            return self._classes[name]
        if name not in self._targets:
            raise ConfigError(f"unknown driver {name!r}; known drivers: {', '.join(self.names()) or 'none'}")
        target, source = self._targets[name]
        cls = _load(name, target, source)
        self._classes[name] = cls
        return cls


def get_driver_class(name: str, registry: DriverRegistry | None = None) -> type[DrivePair]:
    """The DrivePair class for ``name`` (a fresh default registry unless one is given)."""
    return (registry or DriverRegistry()).get(name)
