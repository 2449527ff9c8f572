"""Remote (RTR) frames through the hub: carried end to end between raw socketcand clients, and
dropped exactly where spray_hil.virtual_bus.codec says python-can's stock client drops them."""

from __future__ import annotations

import can

from spray_hil.bus_load import frame_bits_worst_case
from spray_hil.frames import CanFrame
from spray_hil.virtual_bus.codec import extract_messages, format_send, parse_received

MARKER = 0x7FF


def next_frame(client, timeout_s: float = 10.0) -> tuple[CanFrame, int]:
    """The next frame message a raw client receives, decoded with the hub's own codec."""
    client.sock.settimeout(timeout_s)
    while True:
        buf = bytearray(client.buf)
        msgs, _, _ = extract_messages(buf, 256)
        for i, m in enumerate(msgs):
            if m.startswith((b"< frame ", b"< rtr ", b"< error ")):
                rest = b"".join(msgs[i + 1:]) + bytes(buf)
                client.buf = rest
                return parse_received(m)
        chunk = client.sock.recv(4096)
        assert chunk, f"connection closed; had {client.buf!r}"
        client.buf += chunk


def test_rtr_frames_travel_between_raw_clients(hub, raw_factory) -> None:
    sender, receiver = raw_factory(hub).handshake(), raw_factory(hub).handshake()
    sender.sock.sendall(format_send(CanFrame(0x181, b"", is_remote_frame=True), 8)
                        + format_send(CanFrame(0x1ABCDEF0, b"", is_extended_id=True, is_remote_frame=True), 0))
    first, dlc1 = next_frame(receiver)
    second, dlc2 = next_frame(receiver)
    assert (first.arbitration_id, first.is_remote_frame, first.is_extended_id, dlc1) == (0x181, True, False, 8)
    assert (second.arbitration_id, second.is_remote_frame, second.is_extended_id, dlc2) == (0x1ABCDEF0, True, True, 0)
    chan = hub.stats()["channels"]["can0"]
    assert chan["frames_routed"] == 2 and chan["bus_bits"] == frame_bits_worst_case(0) + frame_bits_worst_case(0, True)


def test_stock_client_drops_rtr_frames_it_receives(hub, bus_factory, raw_factory, recv_until) -> None:
    stock = bus_factory(hub)
    raw = raw_factory(hub).handshake()
    hub.wait_for_clients(2)
    raw.sock.sendall(b"< sendrtr 181 8 >" + format_send(CanFrame(MARKER, b"\x01")))
    # convert_ascii_message_to_can_message knows only "< frame " and "< error ": the rtr is lost.
    assert [(m.arbitration_id, m.is_remote_frame) for m in recv_until(stock, MARKER)] == [(MARKER, False)]
    (stock_stats,) = [c for c in hub.stats()["clients"] if c["state"] == "raw" and c["frames_in"] == 0]
    assert stock_stats["frames_out"] == 2  # the hub delivered both; python-can discarded one


def test_stock_client_cannot_send_rtr_frames(hub, bus_factory, raw_factory) -> None:
    stock = bus_factory(hub)
    raw = raw_factory(hub).handshake()
    hub.wait_for_clients(2)
    # convert_can_message_to_ascii_message ignores is_remote_frame: DLC 3 with no bytes is malformed ...
    stock.send(can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=3))
    # ... and DLC 0 turns into a data frame without bytes.
    stock.send(can.Message(arbitration_id=0x182, is_remote_frame=True, dlc=0))
    frame, dlc = next_frame(raw)
    assert (frame.arbitration_id, frame.is_remote_frame, frame.data, dlc) == (0x182, False, b"", 0)
    (stock_stats,) = [c for c in hub.stats()["clients"] if c["frames_in"] == 1]
    assert stock_stats["bad_lines"] == 1
