"""SocketCAN's raw-frame fast path (drivers/socketcan_raw.py): the frame codec against python-can's, the
bus's reads and writes, and the controller over it end to end.

This kernel has no SocketCAN (CONFIG_CAN unset), so the bus runs on a stand-in socket: one end of an
``AF_UNIX``/``SOCK_SEQPACKET`` pair, which like a CAN_RAW socket carries one frame per datagram and
stamps it (``SO_TIMESTAMPNS``). python-can's own ``SocketcanBus.__init__`` runs unchanged (its
CAN-only socket options fail and are logged, as python-can does); only creating and binding the
socket is replaced. What cannot be tested here is the kernel's CAN side: filters, loopback, error
frames, the interface's transmit queue (``tests/drivers/test_transport.py`` opens vcan0 where it exists).
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from can.interfaces.socketcan import socketcan as pc_socketcan
from hypothesis import given
from hypothesis import strategies as st

from spray_hil.config import load_config_file
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.cycle_kernel import compiled_lane_cycle
from spray_hil.drivers.socketcan_raw import (
    BATCH_MAX,
    RECORD,
    RECORDS_PER_READ,
    SocketcanRawBus,
    pack_can_frame,
    unpack_can_frame,
)
from spray_hil.drivers.transport import supports_bounded_read, supports_raw, supports_records
from spray_hil.protocol import DriveState, FaultFlags, Feedback, Heartbeat, encode_feedback, encode_heartbeat
from spray_hil.runtime.loop import ControlLoop
from spray_hil.runtime.rig import config_with_hil
from spray_hil.simulator import simulate
from spray_hil.virtual_bus.drive_sim import VirtualDrives

EFF, RTR, ERR = 0x8000_0000, 0x4000_0000, 0x2000_0000


def test_a_frame_packs_to_struct_can_frame_byte_for_byte() -> None:
    assert pack_can_frame(0x201, b"\xaa\xbb") == bytes.fromhex("01020000" "02" "0000" "02" "aabb000000000000")
    assert pack_can_frame(0x080, b"") == bytes.fromhex("80000000" "00" "0000" "00" "0000000000000000")
    assert unpack_can_frame(bytes.fromhex("81010000" "08" "000000" "0102030405060708"), 17) == (
        0x181, 8, 17, bytes.fromhex("0102030405060708"))
    assert unpack_can_frame(b"\0" * 72, 0) is None  # a CAN FD frame is not a classical one


@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_pack_is_python_cans_frame_for_every_standard_data_frame(can_id: int, data: bytes) -> None:
    msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
    assert pack_can_frame(can_id, data) == pc_socketcan.build_can_frame(msg)


@given(st.integers(0, 0x1FFF_FFFF), st.booleans(), st.booleans(), st.binary(max_size=8), st.integers(0, 2**62))
def test_unpack_reads_what_python_can_writes(can_id: int, extended: bool, remote: bool, data: bytes, stamp: int) -> None:
    if not extended:
        can_id &= 0x7FF
    msg = can.Message(arbitration_id=can_id, is_extended_id=extended, is_remote_frame=remote,
                      data=b"" if remote else data, dlc=len(data))
    word, length, got_stamp, payload = unpack_can_frame(pc_socketcan.build_can_frame(msg), stamp)  # type: ignore[misc]
    ident, dlc, _flags, body = pc_socketcan.dissect_can_frame(pc_socketcan.build_can_frame(msg))
    assert (word, length, got_stamp) == (ident, dlc, stamp)
    assert word & 0x1FFF_FFFF == can_id and bool(word & EFF) == extended and bool(word & RTR) == remote
    assert len(payload) == 8 and payload[:len(body)] == body


@pytest.fixture
def stand_in_sockets(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[..., tuple[socket.socket, socket.socket]]]:
    """Each call: a connected SEQPACKET pair; the next SocketcanBus created gets its first end (with
    ``both``, the one after it the second: two buses wired to each other)."""
    spare: list[socket.socket] = []
    made: list[socket.socket] = []

    def pair(both: bool = False) -> tuple[socket.socket, socket.socket]:
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        made.extend((a, b))
        spare.extend((a, b) if both else (a,))
        return a, b

    monkeypatch.setattr(pc_socketcan, "create_socket", lambda: spare.pop(0))
    monkeypatch.setattr(pc_socketcan, "bind_socket", lambda sock, channel="can0": None)
    monkeypatch.setattr(pc_socketcan.log, "disabled", True)  # the CAN-only options it cannot set here
    yield pair
    for sock in made:
        sock.close()


def _bus(pair: Callable[..., tuple[socket.socket, socket.socket]]) -> tuple[SocketcanRawBus, socket.socket]:
    _, peer = pair()
    return SocketcanRawBus(channel="vcan0"), peer


def test_send_raw_writes_one_frame_per_datagram_in_order(stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]]) -> None:
    bus, peer = _bus(stand_in_sockets)
    with bus:
        assert supports_raw(bus)
        frames = [(0x201, b"\x01\x02\x03\x04\x05\x06\x07"), (0x202, b"\x09"), (0x080, b"\x05\xa1")]
        bus.send_raw(frames)
        got = [peer.recv(100) for _ in frames]
    assert got == [pc_socketcan.build_can_frame(can.Message(arbitration_id=i, data=d, is_extended_id=False))
                   for i, d in frames]


def test_recv_raw_takes_every_queued_frame_with_the_kernels_stamp(stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]]) -> None:
    bus, peer = _bus(stand_in_sockets)
    with bus:
        before = time.time_ns()
        for k in range(3):
            peer.send(pack_can_frame(0x181 + k, bytes([k] * 8)))
        after = time.time_ns()
        batch = bus.recv_raw(0.0)
        assert [(w, n, d) for w, n, _, d in batch] == [(0x181 + k, 8, bytes([k] * 8)) for k in range(3)]
        assert all(before <= ts <= after for _, _, ts, _ in batch)
        assert bus.recv_raw(0.0) == []  # nothing left, and no wait for a zero timeout
        assert bus.recv_raw(0.02) == []  # a timeout


def test_recv_raw_waits_for_the_first_frame(stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]]) -> None:
    bus, peer = _bus(stand_in_sockets)
    with bus:
        timer = threading.Timer(0.05, lambda: peer.send(pack_can_frame(0x182, b"\x07")))
        timer.start()
        batch = bus.recv_raw(5.0)
        timer.join()
    assert [(w, n, d) for w, n, _, d in batch] == [(0x182, 1, b"\x07" + bytes(7))]


def test_recv_raw_bounds_its_batch_so_a_flood_cannot_hold_the_caller(stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]]) -> None:
    bus, peer = _bus(stand_in_sockets)
    with bus:
        for k in range(BATCH_MAX + 6):
            peer.send(pack_can_frame(0x700, bytes([k % 256])))
        first, second = bus.recv_raw(0.0), bus.recv_raw(0.0)
    assert len(first) == BATCH_MAX and len(second) == 6
    assert [d[0] for *_, d in first + second] == [k % 256 for k in range(BATCH_MAX + 6)]


def test_recv_raw_upto_stops_after_the_frames_asked_for_and_leaves_the_rest_queued(
    stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]],
) -> None:
    bus, peer = _bus(stand_in_sockets)
    with bus:
        assert supports_bounded_read(bus)
        for k in range(3):
            peer.send(pack_can_frame(0x181 + k, bytes([k])))
        assert [w for w, *_ in bus.recv_raw_upto(0.0, 2)] == [0x181, 0x182]
        assert [w for w, *_ in bus.recv_raw(0.0)] == [0x183]  # still queued, in order
        assert bus.recv_raw_upto(0.02, 2) == []  # a timeout, as recv_raw's


class _CountingSocket:
    """The bus's socket, counting ``recvmsg`` calls (the system calls of a read)."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock, self.recvmsg_calls = sock, 0

    def recvmsg(self, *args: int) -> tuple[bytes, list[tuple[int, int, bytes]], int, object]:
        self.recvmsg_calls += 1
        return self._sock.recvmsg(*args)

    def __getattr__(self, name: str) -> object:
        return getattr(self._sock, name)


def test_the_driver_reads_a_cycles_two_answers_in_two_calls_and_leaves_a_later_heartbeat_queued(
    stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]],
) -> None:
    """No third ``recvmsg`` that finds the socket empty; the heartbeat behind the answers is the next read's."""
    protocol = load_config_file(config_with_hil("asr", hil={})).hil.protocol
    bus, peer = _bus(stand_in_sockets)
    counting = _CountingSocket(bus.socket)
    bus.socket = counting  # type: ignore[assignment]
    pair = CanDrivePair(bus, protocol)
    try:
        pair.send_cycle(None, 7)  # SYNC 7
        sync = unpack_can_frame(peer.recv(100), 0)
        assert sync is not None and sync[0] == protocol.sync_id and sync[3][0] == 7
        for node in protocol.node_ids:
            fb = encode_feedback(Feedback(node, 7, 1000 + node, 0.5, DriveState.ENABLED, True), protocol)
            peer.send(pack_can_frame(fb.arbitration_id, fb.data))
        hb = encode_heartbeat(Heartbeat(protocol.node_ids[0], DriveState.ENABLED, FaultFlags.NONE, session=3), protocol)
        peer.send(pack_can_frame(hb.arbitration_id, hb.data))
        fb = pair.collect(7, 100_000_000)
        assert fb.raw_counts == tuple(1000 + n for n in protocol.node_ids) and fb.cmd_fresh == (True, True)
        assert counting.recvmsg_calls == 2
        assert pair.session(protocol.node_ids[0]) is None  # the heartbeat is not read yet
        assert [w for w, *_ in bus.recv_raw(0.0)] == [hb.arbitration_id]
    finally:
        pair.close()


def test_a_can_fd_frame_is_skipped_and_counted(stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]]) -> None:
    bus, peer = _bus(stand_in_sockets)
    with bus:
        peer.send(b"\0" * 72)
        peer.send(pack_can_frame(0x181, b"\x01"))
        batch = bus.recv_raw(0.0)
        assert [w for w, *_ in batch] == [0x181] and bus.skipped_fd_frames == 1


def test_a_closed_link_and_a_full_queue_raise_can_errors_naming_the_channel(
    stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]],
) -> None:
    bus, peer = _bus(stand_in_sockets)
    with bus:
        with pytest.raises(can.CanOperationError, match="transmit buffer full"):
            for _ in range(100_000):  # the peer reads nothing: the socket's buffer fills
                bus.send_raw([(0x080, b"\x00\x00")])
        peer.close()
        with pytest.raises(can.CanOperationError, match="vcan0"):
            bus.recv_raw(0.1)


def test_the_controller_runs_unchanged_over_socketcans_raw_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]],
) -> None:
    """The lockstep run over the raw SocketCAN path commands what the offline simulator computes,
    cycle for cycle; on the controller's side no cycle builds or reads a can.Message."""
    cfg = load_config_file(config_with_hil("asr", out_dir=tmp_path, hil={"loop": {
        "time_mode": "lockstep", "startup_timeout_s": 0.5, "lockstep_feedback_timeout_s": 0.5}}))
    hil = cfg.hil
    stand_in_sockets(both=True)
    controller_bus = SocketcanRawBus(channel="can0")
    drives = VirtualDrives(SocketcanRawBus(channel="can0"), cfg, "straight", hil.protocol, hil.drive_logic, "lockstep")

    # the NMT frames of start-up and of the safe stop go through python-can's send; no cycle does
    message_sends: list[can.Message] = []
    real_send = controller_bus.send
    monkeypatch.setattr(controller_bus, "send", lambda msg, timeout=None: (message_sends.append(msg), real_send(msg, timeout)))

    def no_message_read(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("the controller's raw path read a can.Message")

    monkeypatch.setattr(controller_bus, "_recv_internal", no_message_read)
    thread = threading.Thread(target=drives.serve, daemon=True)
    thread.start()
    duration_s = 0.2
    pair = CanDrivePair(controller_bus, hil.protocol)
    try:
        res = ControlLoop(cfg, hil, "straight", pair, duration_s=duration_s, keep_history=True,
                          install_signal_handlers=False).run()
    finally:  # the drives first: the stand-in socket reads as closed once the controller's end is
        drives.close()
        thread.join(5)
        pair.close()
    n = round(duration_s * cfg.controller.rate_hz)
    assert res.cycles == n and res.fault == "" and res.timing["missed_feedback"] == 0
    assert np.array_equal(np.array(res.commands), simulate(cfg, "straight", duration_s).trace.voltage_v)
    assert drives.stats.syncs >= n
    assert 0 < len(message_sends) <= 8 and all(m.arbitration_id == hil.protocol.nmt_id for m in message_sends)


def test_open_bus_gives_the_raw_socketcan_bus_where_socketcan_exists() -> None:
    from spray_hil.drivers.transport import TransportConfig, open_bus, socketcan_available

    ok, why = socketcan_available()
    if not ok:
        pytest.skip(f"SocketCAN not available here: {why}")
    try:
        bus = open_bus(TransportConfig(interface="socketcan", channel="vcan0"))
    except Exception as exc:  # noqa: BLE001 - no vcan0 configured on this machine
        pytest.skip(f"vcan0 not available: {exc}")
    with bus:
        assert isinstance(bus, SocketcanRawBus) and supports_raw(bus)



def test_records_are_the_frames_with_the_kernels_stamp_two_a_read(
        stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]]) -> None:
    """A compiled cycle's read: the cycle's two answers as hub-link records; a third frame stays queued."""
    bus, peer = _bus(stand_in_sockets)
    with bus:
        assert supports_records(bus) and bus.record_layout == (24, 16, 8)
        before = time.time_ns()
        frames = [(0x181, bytes(range(8))), (0x182, bytes(range(8, 16))), (0x701, b"\x05")]
        for ident, data in frames:
            peer.send(pack_can_frame(ident, data))
        after = time.time_ns()
        buf = np.zeros(64 * 24, np.uint8)
        n = bus.recv_records_into(memoryview(buf))
        assert n == 2 * 24 == RECORDS_PER_READ * RECORD.size
        got = list(RECORD.iter_unpack(buf[:n].tobytes()))
        assert [(i, d, p) for i, d, _, p in got] == [(0x181, 8, frames[0][1]), (0x182, 8, frames[1][1])]
        assert all(before <= ts <= after for _, _, ts, _ in got)
        # given back, they come first, then the frame still queued
        bus.unread_records(memoryview(buf[:n]))
        assert bus.recv_records_into(memoryview(buf)) == -1
        batch = bus.recv_raw(0.0)
        assert [(i, d) for i, d, _, _ in batch] == [(0x181, 8), (0x182, 8), (0x701, 1)]
        assert [ts for _, _, ts, _ in batch[:2]] == [ts for _, _, ts, _ in got]
        assert bus.recv_records_into(memoryview(buf)) == 0  # nothing left, and no wait


def test_sent_records_are_the_raw_paths_frames(stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]]) -> None:
    bus, peer = _bus(stand_in_sockets)
    with bus:
        frames = [(0x201, b"\x01\x02\x03\x04\x05\x06\x07"), (0x202, b"\x09\x08\x07\x06\x05\x04\x03"), (0x080, b"\x05\xa1")]
        records = b"".join(RECORD.pack(i, len(d), 123, d) for i, d in frames)
        bus.send_records(memoryview(records))
        got = [peer.recv(100) for _ in frames]
    assert got == [pack_can_frame(i, d) for i, d in frames]


@pytest.mark.skipif(compiled_lane_cycle() is None, reason="numba is not installed: the compiled cycle is optional")
def test_a_real_time_run_takes_its_plain_cycles_compiled_over_socketcan(
    tmp_path: Path, stand_in_sockets: Callable[..., tuple[socket.socket, socket.socket]],
) -> None:
    """The robot's bus gets the compiled cycle too: a real-time run over the raw SocketCAN path, the
    drives accepting every command whichever path sent it."""
    cfg = load_config_file(config_with_hil("asr", out_dir=tmp_path, hil={
        "loop": {"time_mode": "realtime", "warmup_s": 0.0, "feedback_timeout_fraction": 2.0,
                 "max_missed_feedback": 50, "max_stall_s": 0.25},
        "drive_logic": {"watchdog_timeout_ns": 300_000_000}, "realtime": {"enabled": False}}))
    hil = cfg.hil
    stand_in_sockets(both=True)
    controller_bus = SocketcanRawBus(channel="can0")
    drives = VirtualDrives(SocketcanRawBus(channel="can0"), cfg, "straight", hil.protocol, hil.drive_logic, "realtime")
    thread = threading.Thread(target=drives.serve, daemon=True)
    thread.start()
    pair = CanDrivePair(controller_bus, hil.protocol)
    try:
        res = ControlLoop(cfg, hil, "straight", pair, duration_s=0.6, install_signal_handlers=False).run()
    finally:
        drives.close()
        thread.join(5)
        pair.close()
    assert res.fault == ""
    assert res.timing["compiled_cycles"] > 0.5 * res.cycles
    summary = drives.summary()
    for node in summary["nodes"]:  # type: ignore[union-attr]
        assert node["rejected"] == {}, node
