"""The base of every configuration model and the one way validation errors reach the user.

Every section of a run configuration (``spray_hil.config``), of its ``hil:`` part
(``spray_hil.hil_config``) and of a fault script (``spray_hil.virtual_bus.faults``) is a
:class:`Frozen` model; every place that validates user input (a file, a built-in, a
command-line override) reports pydantic's errors through :func:`format_validation_error`:
one line per wrong field, ``<source>: <field path or option>: <reason> (got <value>)``,
never pydantic's multi-line text or its documentation URL.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

# inputs longer than this are cut in messages: an error line stays one readable line
_GOT_MAX_CHARS = 60
# pydantic prefixes the text of a ValueError/AssertionError raised in a validator with these
_PREFIXES = ("Value error, ", "Assertion failed, ")


class Frozen(BaseModel):
    """Base for every config model: immutable, strict about keys, finite numbers."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


def _got(value: Any) -> str:
    if isinstance(value, (dict, list, tuple, BaseModel)):
        return ""  # a whole section: the field path already says where
    text = repr(value)
    if len(text) > _GOT_MAX_CHARS:
        text = text[: _GOT_MAX_CHARS - 1] + "…"
    return f" (got {text})"


def _one_line(text: str) -> str:
    return " ".join(text.split())


def format_validation_error(source: str, err: ValidationError, *, prefix: str = "",
                            labels: Mapping[str, str] | None = None) -> str:
    """One line per error: ``source: where: reason (got value)``.

    ``prefix`` is prepended to every field path (e.g. ``"hil."`` for a section validated on
    its own); ``labels`` renames field paths the user did not write, e.g.
    ``{"hil.transport.port": "--port"}`` for a command-line option. A model-level check has no
    field of its own: its message names the fields itself.
    """
    lines: list[str] = []
    seen: set[str] = set()
    for e in err.errors(include_url=False):
        # union members appear in the location as their type name (e.g. 'TankConfig'): not a key the user wrote
        loc = [str(p) for p in e["loc"] if not (isinstance(p, str) and p[:1].isupper())]
        path = prefix + ".".join(loc) if loc else prefix.rstrip(".")
        where = (labels or {}).get(path, path)
        msg = e["msg"]
        for p in _PREFIXES:
            msg = msg.removeprefix(p)
        if e["type"] == "extra_forbidden":
            reason = "unknown key (misspelt?)"
        else:
            reason = msg + _got(e.get("input"))
        line = _one_line(f"{source}: {where}: {reason}" if where else f"{source}: {reason}")
        if line not in seen:
            seen.add(line)
            lines.append(line)
    return "\n".join(lines) or f"{source}: invalid configuration"
