"""The hub's binary link: the pure record codec (byte literals, round trips) and the
``sprayhub`` python-can interface against a real hub, beside stock socketcand clients."""

from __future__ import annotations

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from spray_hil.errors import FrameError
from spray_hil.frames import CanFrame
from spray_hil.virtual_bus.local_link import local_address
from spray_hil.virtual_bus.local_link import supported as local_link_supported
from spray_hil.virtual_bus.fastlink import RECORD_SIZE, decode_record, encode_record, split_records
from spray_hil.virtual_bus.fastlink_bus import SprayHubBus
from spray_hil.virtual_bus.hub import SocketcandHub

from typing import Any as BusFactory  # the bus_factory fixture of conftest.py


def test_record_byte_literals() -> None:
    frame = CanFrame(0x201, bytes.fromhex("DEADBEEF"), timestamp_ns=0x0102030405060708)
    assert encode_record(frame) == bytes.fromhex("01020000" "04000000" "0807060504030201" "DEADBEEF00000000")
    ext = CanFrame(0x1ABCDEF, b"", is_extended_id=True)
    assert encode_record(ext) == bytes.fromhex("EFCDAB81" "00000000" "0000000000000000" "0000000000000000")
    rtr = CanFrame(0x300, b"", is_remote_frame=True)
    assert encode_record(rtr, remote_dlc=4) == bytes.fromhex("00030040" "04000000" + "00" * 16)
    assert decode_record(encode_record(rtr, remote_dlc=4)) == (rtr, 4)


def test_records_refuse_what_classical_can_cannot_carry() -> None:
    with pytest.raises(FrameError, match="dlc 9"):
        decode_record(bytes.fromhex("80000000" "09000000") + bytes(16))
    with pytest.raises(FrameError, match="more than 11 bits"):
        decode_record(bytes.fromhex("00080000" "00000000") + bytes(16))


def test_split_keeps_a_partial_record() -> None:
    two = encode_record(CanFrame(1, b"\x01")) + encode_record(CanFrame(2, b"\x02"))
    records, used = split_records(two + two[:5])
    assert used == 2 * RECORD_SIZE and [r[0] for r in records] == [1, 2]
    assert split_records(two[:RECORD_SIZE - 1]) == ([], 0)


@given(
    can_id=st.integers(0, 0x7FF),
    ext_id=st.integers(0, 0x1FFF_FFFF),
    extended=st.booleans(),
    data=st.binary(max_size=8),
    ts=st.integers(0, 2**63 - 1),
)
def test_record_round_trip(can_id: int, ext_id: int, extended: bool, data: bytes, ts: int) -> None:
    frame = CanFrame(ext_id if extended else can_id, data, is_extended_id=extended, timestamp_ns=ts)
    record = encode_record(frame)
    assert len(record) == RECORD_SIZE
    assert decode_record(record) == (frame, len(data))


@pytest.fixture
def fast_factory() -> object:
    buses: list[SprayHubBus] = []

    def make(hub: SocketcandHub) -> SprayHubBus:
        bus = can.Bus(interface="sprayhub", channel="can0", host=hub.host, port=hub.port)
        assert isinstance(bus, SprayHubBus)
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        bus.shutdown()


def _drain(bus: can.BusABC, n: int) -> list[can.Message]:
    got = []
    while len(got) < n:
        msg = bus.recv(5.0)
        assert msg is not None, f"only {len(got)} of {n} frames arrived"
        got.append(msg)
    return got


def test_binary_and_ascii_clients_share_one_bus(hub: SocketcandHub, fast_factory: object,
                                                bus_factory: BusFactory) -> None:
    sender, fast_rx = fast_factory(hub), fast_factory(hub)  # type: ignore[operator]
    ascii_rx = bus_factory(hub)
    hub.wait_for_clients(3)
    sent = [can.Message(arbitration_id=0x80, data=b"\x07", is_extended_id=False),
            can.Message(arbitration_id=0x201, data=bytes(range(8)), is_extended_id=False),
            can.Message(arbitration_id=0x1234567, data=b"\xAA", is_extended_id=True)]
    with sender.batch():
        for msg in sent:
            sender.send(msg)
    for rx in (fast_rx, ascii_rx):
        got = _drain(rx, len(sent))
        assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got] == [
            (m.arbitration_id, bytes(m.data), m.is_extended_id) for m in sent]
    ascii_rx.send(can.Message(arbitration_id=0x181, data=b"\xAA\xBB", is_extended_id=False))
    (back,) = _drain(fast_rx, 1)
    assert (back.arbitration_id, bytes(back.data)) == (0x181, b"\xAA\xBB")
    assert back.timestamp > 1.6e9  # the hub's wall-clock stamp


def test_binary_clients_carry_remote_frames(hub: SocketcandHub, fast_factory: object) -> None:
    a, b = fast_factory(hub), fast_factory(hub)  # type: ignore[operator]
    a.send(can.Message(arbitration_id=0x300, is_remote_frame=True, dlc=4, is_extended_id=False))
    (msg,) = _drain(b, 1)
    assert msg.is_remote_frame and msg.dlc == 4 and msg.arbitration_id == 0x300


def test_bad_records_are_counted_not_routed(hub: SocketcandHub, fast_factory: object) -> None:
    a, b = fast_factory(hub), fast_factory(hub)  # type: ignore[operator]
    a._write(bytes.fromhex("80000000" "09000000") + bytes(16))  # dlc 9
    a.send(can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False))
    (msg,) = _drain(b, 1)
    assert msg.arbitration_id == 0x10
    clients = hub.stats()["clients"]
    assert sum(c["bad_lines"] for c in clients) == 1


def test_close_is_safe_twice(hub: SocketcandHub) -> None:
    bus = SprayHubBus(channel="can0", host=hub.host, port=hub.port)
    bus.shutdown()
    bus.shutdown()


def test_connect_refused_is_an_initialization_error() -> None:
    with pytest.raises(can.CanInitializationError, match="cannot connect"):
        SprayHubBus(channel="can0", host="127.0.0.1", port=1, connect_timeout=0.5)


def _drain_raw(bus: SprayHubBus, n: int) -> list[tuple[int, int, int, bytes]]:
    got: list[tuple[int, int, int, bytes]] = []
    while len(got) < n:
        batch = bus.recv_raw(5.0)
        assert batch, f"only {len(got)} of {n} frames arrived"
        got.extend(batch)
    return got


def test_raw_fast_path_carries_the_same_frames(hub: SocketcandHub, fast_factory: object,
                                               bus_factory: BusFactory) -> None:
    sender, fast_rx = fast_factory(hub), fast_factory(hub)  # type: ignore[operator]
    ascii_rx = bus_factory(hub)
    hub.wait_for_clients(3)
    frames = [(0x201, bytes(range(8))), (0x202, b"\x01\x02"), (0x080, b"\x07")]
    sender.send_raw(frames)
    got = _drain_raw(fast_rx, 3)
    assert [(w, dlc, data[:dlc]) for w, dlc, _ts, data in got] == [(i, len(d), d) for i, d in frames]
    assert all(len(data) == 8 and ts > 1_600_000_000 * 10**9 for _w, _dlc, ts, data in got)
    # a stock client sees exactly the same frames, in the same order
    assert [(m.arbitration_id, bytes(m.data)) for m in _drain(ascii_rx, 3)] == frames
    assert fast_rx.recv_raw(0.01) == []  # a timeout is an empty list


def test_raw_receive_keeps_order_after_a_message_receive(hub: SocketcandHub, fast_factory: object) -> None:
    a, b = fast_factory(hub), fast_factory(hub)  # type: ignore[operator]
    hub.wait_for_clients(2)
    a.send_raw([(0x10 + i, bytes([i])) for i in range(4)])
    first = b.recv(5.0)  # decodes the whole read into messages; the rest must not be lost
    assert first is not None and first.arbitration_id == 0x10
    rest = _drain_raw(b, 3)
    assert [w for w, *_ in rest] == [0x11, 0x12, 0x13]
    assert [data[:1] for *_, data in rest] == [b"\x01", b"\x02", b"\x03"]


def test_raw_send_joins_an_open_batch(hub: SocketcandHub, fast_factory: object) -> None:
    a, b = fast_factory(hub), fast_factory(hub)  # type: ignore[operator]
    hub.wait_for_clients(2)
    with a.batch():
        a.send(can.Message(arbitration_id=0x7, data=b"\x01", is_extended_id=False))
        a.send_raw([(0x8, b"\x02")])
    assert [w for w, *_ in _drain_raw(b, 2)] == [0x7, 0x8]


def test_raw_receive_reports_a_closed_hub(hub: SocketcandHub, fast_factory: object) -> None:
    a = fast_factory(hub)  # type: ignore[operator]
    hub.wait_for_clients(1)
    hub.close()
    with pytest.raises(can.CanOperationError, match="closed"):
        for _ in range(100):
            a.recv_raw(0.05)


@pytest.mark.skipif(not local_link_supported(), reason="no abstract Unix sockets on this OS: TCP only")
def test_a_client_on_the_hubs_machine_takes_its_local_socket_and_shares_the_bus_with_tcp_clients(
        hub: SocketcandHub) -> None:
    assert hub.local_address == local_address(hub.port)
    local = SprayHubBus(channel="can0", host="127.0.0.1", port=hub.port)
    tcp = SprayHubBus(channel="can0", host="127.0.0.1", port=hub.port, local_socket=False)
    ascii_client = can.Bus(interface="socketcand", channel="can0", host=hub.host, port=hub.port)
    try:
        assert (local.link, tcp.link) == ("unix", "tcp") and "local socket" in local.channel_info
        hub.wait_for_clients(3)
        local.send_raw([(0x181, b"\x01\x02")])
        assert _drain_raw(tcp, 1)[0][:2] == (0x181, 2)
        assert _drain(ascii_client, 1)[0].arbitration_id == 0x181
        tcp.send(can.Message(arbitration_id=0x201, data=b"\x07", is_extended_id=False))
        assert _drain_raw(local, 1)[0][:2] == (0x201, 1)
        peers = sorted(c["peer"] for c in hub.stats()["clients"])
        assert "local socket" in peers and sum(p.startswith("127.0.0.1:") for p in peers) == 2
    finally:
        for bus in (local, tcp, ascii_client):
            bus.shutdown()


def test_a_tcp_only_hub_has_no_local_socket_and_clients_fall_back_to_tcp() -> None:
    with SocketcandHub(port=0, local_socket=False) as tcp_hub:
        assert tcp_hub.local_address is None
        bus = SprayHubBus(channel="can0", host="127.0.0.1", port=tcp_hub.port)
        try:
            assert bus.link == "tcp"
        finally:
            bus.shutdown()


def test_a_hub_bound_beyond_loopback_offers_no_local_socket() -> None:
    # the local socket is for a loopback hub only: a hub given another address keeps to TCP
    assert not SocketcandHub(host="10.0.0.1", port=0).local_socket  # constructed, never started
