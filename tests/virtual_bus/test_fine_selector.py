"""The hub's selector: short waits end at their deadline, never before it, and an event ends them at once."""

from __future__ import annotations

import selectors
import socket
import time

import pytest

from spray_hil.virtual_bus.hub import FineEpollSelector


@pytest.mark.parametrize("timeout_s", [0.0003, 0.0012, 0.0037, 0.0095])
def test_a_wait_with_nothing_ready_ends_empty_and_not_before_its_deadline(timeout_s: float) -> None:
    a, b = socket.socketpair()
    with FineEpollSelector() as sel, a, b:
        sel.register(a, selectors.EVENT_READ)
        t0 = time.monotonic()
        assert sel.select(timeout_s) == []
        assert time.monotonic() - t0 >= timeout_s * 0.999  # a load can only make it later


@pytest.mark.parametrize("timeout_s", [0.0003, 0.0012, 0.0095, None])
def test_a_ready_socket_is_reported_whatever_the_timeout(timeout_s: float | None) -> None:
    a, b = socket.socketpair()
    with FineEpollSelector() as sel, a, b:
        sel.register(a, selectors.EVENT_READ, data="a")
        b.send(b"x")
        ready = sel.select(timeout_s)
        assert [(key.data, events) for key, events in ready] == [("a", selectors.EVENT_READ)]
