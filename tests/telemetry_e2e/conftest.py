"""Fixtures of the end-to-end telemetry/recording tests (helpers in e2e_rig.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from spray_hil.runtime.rig import Child, start_hub


@pytest.fixture
def hub() -> Iterator[tuple[Child, int]]:
    """A socketcand hub process on 127.0.0.1 (``--stats-json``): (child, port)."""
    child, port = start_hub()
    try:
        yield child, port
    finally:
        child.kill()


@pytest.fixture
def children() -> Iterator[list[Child]]:
    """Processes a test starts; killed at the end whatever happened."""
    started: list[Child] = []
    try:
        yield started
    finally:
        for child in reversed(started):
            child.kill()
