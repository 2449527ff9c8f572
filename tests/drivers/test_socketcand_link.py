"""CanDrivePair over python-can's real socketcand client against a minimal socketcand server.

The server speaks the socketcand raw-mode protocol on 127.0.0.1 and plays both
drives: every SYNC it receives is answered with two feedback frames. Closing
its side must surface as BusError (python-can's recv() returns None on EOF just
like on a timeout).
"""

from __future__ import annotations

import socket
import threading
import time

import pytest

from spray_hil.drivers.base import WheelCommand
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import TransportConfig, open_bus
from spray_hil.errors import BusError
from spray_hil.frames import CanFrame
from spray_hil.protocol import (
    DriveState,
    FaultFlags,
    Feedback,
    Heartbeat,
    ProtocolConfig,
    Sync,
    VoltageCommand,
    decode,
    encode_feedback,
    encode_heartbeat,
)


class MiniSocketcand:
    def __init__(self, protocol: ProtocolConfig) -> None:
        self.protocol = protocol
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.received: list[CanFrame] = []
        self.conn: socket.socket | None = None
        self.connected = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            try:
                conn.sendall(b"< hi >")
                first = conn.recv(256)
            except OSError:
                first = b""
            if not first:  # open_bus() probes reachability with a bare connect
                conn.close()
                continue
            assert first.startswith(b"< open "), first
            conn.sendall(b"< ok >")
            assert conn.recv(256) == b"< rawmode >"
            conn.sendall(b"< ok >")
            # python-can's stock client reads that "< ok >" with one recv() and fails if a frame
            # arrives in the same read: hold the first frames as the hub does (handshake_grace_s)
            time.sleep(0.2)
            for node in self.protocol.node_ids:  # the drives announce their sessions (here: 0)
                hb = encode_heartbeat(Heartbeat(node, DriveState.DISABLED, FaultFlags.NONE), self.protocol)
                conn.sendall(f"< frame {hb.arbitration_id:03X} 0.000000 {hb.data.hex().upper()} >".encode())
            self.conn = conn
            self.connected.set()
            self._relay(conn)
            return

    def _relay(self, conn: socket.socket) -> None:
        buf = b""
        while True:
            try:
                chunk = conn.recv(4096)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            while b">" in buf:
                line, _, buf = buf.partition(b">")
                parts = line.decode().strip("< ").split()
                if parts[0] != "send":
                    continue
                ident, data = int(parts[1], 16), bytes(int(x, 16) for x in parts[3:])
                frame = CanFrame(ident, data)
                self.received.append(frame)
                msg = decode(frame, self.protocol)
                if isinstance(msg, Sync):
                    for node, counts in zip(self.protocol.node_ids, (100, 200), strict=True):
                        fb = encode_feedback(Feedback(node, msg.counter, counts, 0.5, DriveState.DISABLED), self.protocol)
                        conn.sendall(f"< frame {fb.arbitration_id:03X} 0.000000 {fb.data.hex().upper()} >".encode())

    def drop_client(self) -> None:
        assert self.conn is not None
        self.conn.shutdown(socket.SHUT_RDWR)
        self.conn.close()

    def close(self) -> None:
        self.listener.close()
        if self.conn is not None:
            self.conn.close()


@pytest.fixture
def server(protocol: ProtocolConfig):
    srv = MiniSocketcand(protocol)
    yield srv
    srv.close()


def _driver(server: MiniSocketcand, protocol: ProtocolConfig) -> CanDrivePair:
    transport = TransportConfig(interface="socketcand", channel="vcan0", port=server.port)
    return CanDrivePair.open(transport=transport, protocol=protocol)


def test_cycle_over_socketcand(server: MiniSocketcand, protocol: ProtocolConfig) -> None:
    with _driver(server, protocol) as driver:
        fb = driver.cycle(WheelCommand(1.25, -2.5), 3, 10_000_000_000)
        assert fb.raw_counts == (100, 200) and fb.current_a == (0.5, 0.5)
        sent = [decode(f, protocol) for f in server.received]
        assert sent[:2] == [VoltageCommand(1, 1.25, True, 0), VoltageCommand(2, -2.5, True, 0)]
        assert sent[2] == Sync(3)


def test_dead_socketcand_link_raises_bus_error_not_timeout(server: MiniSocketcand, protocol: ProtocolConfig) -> None:
    with _driver(server, protocol) as driver:
        driver.cycle(None, 0, 10_000_000_000)
        server.drop_client()
        # a long timeout: a driver that mistook EOF for "no frame yet" would fail with TimeoutError_
        with pytest.raises(BusError, match="closed the connection|failed|down"):
            for k in range(1, 4):  # the first send after the peer closed may still succeed
                driver.cycle(None, k, 30_000_000_000)
        health = driver.health()
        assert not health.link_up and health.link_error
        with pytest.raises(BusError, match="down"):
            driver.cycle(None, 9, 30_000_000_000)


def test_no_socketcand_server_is_a_clear_bus_error() -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        free_port = probe.getsockname()[1]
    cfg = TransportConfig(interface="socketcand", port=free_port, connect_timeout_ns=200_000_000)
    with pytest.raises(BusError, match=f"no socketcand server reachable at 127.0.0.1:{free_port}"):
        open_bus(cfg)
