"""open_bus(), TransportConfig and the CanFrame <-> can.Message conversion."""

from __future__ import annotations

import time

import can
import pytest
from drive_fakes import unique_channel
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from spray_hil.drivers.transport import (
    ALLOWED_INTERFACES,
    TransportConfig,
    clock_pair,
    frame_to_message,
    link_dead_reason,
    message_to_frame,
    open_bus,
    socketcan_available,
)
from spray_hil.errors import BusError, ConfigError, FrameError
from spray_hil.frames import CanFrame

SOCKETCAN_OK, SOCKETCAN_WHY = socketcan_available()


def test_virtual_buses_exchange_frames() -> None:
    cfg = TransportConfig(interface="virtual", channel=unique_channel())
    with open_bus(cfg) as a, open_bus(cfg) as b:
        frame = CanFrame(0x123, b"\xde\xad\xbe\xef")
        a.send(frame_to_message(frame))
        got = b.recv(timeout=5)
        assert got is not None
        assert message_to_frame(got, 7) == CanFrame(0x123, b"\xde\xad\xbe\xef", timestamp_ns=7)
        assert link_dead_reason(b) is None
    assert link_dead_reason(b) == "bus was shut down"


def test_no_other_python_can_backend_can_be_configured() -> None:
    # every backend python-can registers beyond the allowed ones is refused — the UDP multicast one,
    # whose traffic leaves the machine, among them — by the model and again at open_bus
    import can.interfaces

    others = sorted(set(can.interfaces.BACKENDS) - set(ALLOWED_INTERFACES))
    assert len(others) > 10  # the registry was read, not an empty set
    for name in others:
        with pytest.raises(ValidationError, match="interface"):
            TransportConfig(interface=name)  # type: ignore[arg-type]
        forged = TransportConfig.model_construct(interface=name, channel="x")
        with pytest.raises(ConfigError, match=name):
            open_bus(forged)


def test_unknown_fields_and_remote_hosts_are_rejected() -> None:
    with pytest.raises(ValidationError, match="extra"):
        TransportConfig(interface="virtual", bogus=1)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="not a loopback address"):
        TransportConfig(interface="socketcand", host="192.0.2.10")
    assert TransportConfig(interface="socketcand", host="192.0.2.10", allow_remote=True).host == "192.0.2.10"
    assert TransportConfig(interface="socketcand", host="::1").host == "::1"


@pytest.mark.skipif(SOCKETCAN_OK, reason="this kernel supports AF_CAN; the refusal path cannot be exercised")
def test_socketcan_unavailable_is_a_clear_bus_error() -> None:
    with pytest.raises(BusError, match="SocketCAN unavailable"):
        open_bus(TransportConfig(interface="socketcan", channel="vcan0"))


@pytest.mark.skipif(not SOCKETCAN_OK, reason=f"SocketCAN not available here: {SOCKETCAN_WHY}")
def test_socketcan_vcan0_round_trip() -> None:
    cfg = TransportConfig(interface="socketcan", channel="vcan0", receive_own_messages=True)
    try:
        bus = open_bus(cfg)
    except BusError as exc:
        pytest.skip(f"AF_CAN works but vcan0 is not usable (ip link add vcan0 type vcan): {exc}")
    with bus:
        bus.send(frame_to_message(CanFrame(0x181, b"\x01\x02")))
        got = bus.recv(timeout=5)
        assert got is not None and message_to_frame(got).data == b"\x01\x02"


@settings(deadline=None)
@given(
    ext=st.booleans(),
    ident=st.integers(0, 0x1FFFFFFF),
    data=st.binary(max_size=8),
    ts=st.integers(0, 2**62),
)
def test_frame_message_round_trip(ext: bool, ident: int, data: bytes, ts: int) -> None:
    frame = CanFrame(ident if ext else ident & 0x7FF, data, is_extended_id=ext, timestamp_ns=ts)
    assert message_to_frame(frame_to_message(frame), ts) == frame


def test_fd_and_remote_messages() -> None:
    with pytest.raises(FrameError, match="FD"):
        message_to_frame(can.Message(arbitration_id=1, data=bytes(12), is_fd=True))
    rtr = message_to_frame(can.Message(arbitration_id=0x201, is_remote_frame=True, dlc=4, is_extended_id=False))
    assert rtr.is_remote_frame and rtr.data == b""


def test_clock_pair_reads_both_clocks_together() -> None:
    m0, w0 = time.monotonic_ns(), time.time_ns()
    mono, wall = clock_pair()
    m1, w1 = time.monotonic_ns(), time.time_ns()
    assert m0 <= mono <= m1 and w0 <= wall <= w1
