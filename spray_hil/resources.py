"""Files spray-hil ships: built-in configs, fault scripts, Zenoh configs and the DBC.

Everything is read through :mod:`importlib.resources`, so a checkout, an editable
install and a wheel in site-packages find the same files. A command-line value that
names an existing file is that file; otherwise it is looked up by name among the
built-ins (``asr``, ``faults/realistic``, ``zenoh/controller``, …).
"""

from __future__ import annotations

from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

from spray_hil.errors import ConfigError

_CONFIGS = "spray_hil.configs"


def _root() -> Traversable:
    return resources.files(_CONFIGS)


def _names(folder: Traversable, suffix: str) -> list[str]:
    if not folder.is_dir():
        return []
    return sorted(p.name.removesuffix(suffix) for p in folder.iterdir() if p.name.endswith(suffix))


def builtin_config_names() -> list[str]:
    """The robot configs shipped with the package (``asr``, ``paper``, …)."""
    return _names(_root(), ".yaml")


def builtin_fault_names() -> list[str]:
    """The fault scripts shipped with the package (``realistic``, ``harsh``, …)."""
    return _names(_root() / "faults", ".yaml")


def builtin_config(name: str) -> Traversable:
    """A shipped robot config by name."""
    entry = _root() / f"{name}.yaml"
    if not entry.is_file():
        raise ConfigError(
            f"no built-in config named {name!r}: give a YAML file or one of {', '.join(builtin_config_names())}"
        )
    return entry


def builtin_fault_script(name: str) -> Traversable:
    """A shipped fault script by name."""
    entry = _root() / "faults" / f"{name}.yaml"
    if not entry.is_file():
        raise ConfigError(
            f"no built-in fault script named {name!r}: give a YAML file or one of {', '.join(builtin_fault_names())}"
        )
    return entry


def zenoh_config(name: str) -> Traversable:
    """A shipped Zenoh json5 config, e.g. ``controller`` or ``secure/telemetry``."""
    entry = _root() / "zenoh"
    for part in f"{name}.json5".split("/"):
        entry = entry / part
    if not entry.is_file():
        raise ConfigError(f"no shipped Zenoh config named {name!r}")
    return entry


def fault_script_source(arg: str | Path) -> tuple[str, str]:
    """A ``--faults`` value: (text, where it came from) of a file or a built-in name."""
    p = Path(arg)
    if p.suffix in (".yaml", ".yml") or p.exists():
        try:
            return p.read_text(encoding="utf-8"), str(p)
        except FileNotFoundError as exc:
            raise ConfigError(f"{p}: fault script not found") from exc
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p}: cannot read fault script: {exc}") from exc
    entry = builtin_fault_script(str(arg))
    return entry.read_text(encoding="utf-8"), f"{arg} (built-in)"


def dbc_text() -> str:
    """The DBC of the spray-drive protocol (the wire format's source of truth)."""
    return resources.files("spray_hil").joinpath("spray_drive.dbc").read_text(encoding="utf-8")
