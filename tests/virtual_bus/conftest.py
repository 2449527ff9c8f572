"""Fixtures for the socketcand hub tests: in-process hubs, stock python-can clients, raw sockets."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

from spray_hil.runtime.rig import wait_until as rig_wait_until
from spray_hil.virtual_bus.hub import SocketcandHub

HubFactory = Callable[..., SocketcandHub]
BusFactory = Callable[..., can.BusABC]


@pytest.fixture
def hub_factory() -> Iterator[HubFactory]:
    hubs: list[SocketcandHub] = []

    def make(**kwargs: Any) -> SocketcandHub:
        hub = SocketcandHub(port=0, **kwargs).start()
        hubs.append(hub)
        return hub

    yield make
    for hub in hubs:
        hub.close()


@pytest.fixture
def hub(hub_factory: HubFactory) -> SocketcandHub:
    return hub_factory()


@pytest.fixture
def bus_factory() -> Iterator[BusFactory]:
    buses: list[can.BusABC] = []

    def make(hub: SocketcandHub, channel: str = "can0") -> can.BusABC:
        bus = can.Bus(interface="socketcand", host=hub.host, port=hub.port, channel=channel)
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        bus.shutdown()


class RawClient:
    """A hand-driven socketcand connection, for traffic the stock client never sends."""

    def __init__(self, hub: SocketcandHub, rcvbuf: int | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:  # before connect, so the window is small from the start
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(10.0)
        self.sock.connect((hub.host, hub.port))
        self.buf = b""

    def expect(self, token: bytes) -> None:
        while token not in self.buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise AssertionError(f"connection closed while waiting for {token!r}; got {self.buf!r}")
            self.buf += chunk
        self.buf = self.buf[self.buf.index(token) + len(token):]

    def handshake(self, channel: str = "can0") -> RawClient:
        self.expect(b"< hi >")
        self.sock.sendall(f"< open {channel} >".encode())
        self.expect(b"< ok >")
        self.sock.sendall(b"< rawmode >")
        self.expect(b"< ok >")
        return self

    def closed_by_peer(self, timeout_s: float = 10.0) -> bool:
        self.sock.settimeout(timeout_s)
        try:
            while self.sock.recv(4096):
                pass
        except TimeoutError:
            return False
        except ConnectionResetError:
            return True
        return True

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def raw_factory() -> Iterator[Callable[..., RawClient]]:
    clients: list[RawClient] = []

    def make(hub: SocketcandHub, rcvbuf: int | None = None) -> RawClient:
        client = RawClient(hub, rcvbuf)
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.close()


def _recv_frames(bus: can.BusABC, count: int, timeout_s: float = 10.0,
                 errors: bool = False) -> list[can.Message]:
    """The next ``count`` data frames (error frames too if ``errors``); fewer on timeout."""
    got: list[can.Message] = []
    deadline = time.monotonic() + timeout_s
    while len(got) < count and time.monotonic() < deadline:
        msg = bus.recv(timeout=max(0.0, deadline - time.monotonic()))
        if msg is not None and (errors or not msg.is_error_frame):
            got.append(msg)
    return got


def _recv_until(bus: can.BusABC, arbitration_id: int, timeout_s: float = 10.0) -> list[can.Message]:
    """Everything received up to and including the first frame with ``arbitration_id``."""
    got: list[can.Message] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = bus.recv(timeout=max(0.0, deadline - time.monotonic()))
        if msg is None:
            continue
        got.append(msg)
        if not msg.is_error_frame and msg.arbitration_id == arbitration_id:
            return got
    raise AssertionError(f"no frame 0x{arbitration_id:X} within {timeout_s} s; got {len(got)} others, "
                         f"last {got[-3:]}")


@pytest.fixture
def recv_frames() -> Callable[..., list[can.Message]]:
    return _recv_frames


@pytest.fixture
def recv_until() -> Callable[..., list[can.Message]]:
    return _recv_until


@pytest.fixture
def wait_until() -> Callable[..., object]:
    """The rig's one :func:`~spray_hil.runtime.rig.wait_until`, as ``wait_until(predicate, what, timeout_s=10)``."""
    return lambda predicate, what, timeout_s=10.0: rig_wait_until(predicate, timeout_s, what, poll_s=0.005)
